"""Evaluation: the scenario suite's rollouts (``evaluate``), the KPIs (pure: arrays in,
numbers out; ``kpi``, ``kpi_detection``), the detector's calibration (``detection``),
the trajectory summaries and a job's figures.
"""
