"""Running jobs: the job steps, seed sets, evaluate-only runs, the sweep callback and the
command line's prechecks, progress, ``sync``, ``ui`` and the ``cps-bench`` console.
"""
