"""The report of a sweep: reading its jobs and writing the tables (``build``), statistics,
paired comparisons, the claims, the canary, detection, the oracle, robustness, figures.
``python -m cps_bench.report <sweep dir>`` builds it.
"""
