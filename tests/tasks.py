"""Overrides the unit tests share: the task some hand computations are written for."""

# the paper's task: its one reference step (1 -> 2 at 5 s) and no process disturbance
PAPER_TASK = ["episode.reference=paper", "disturbance=none"]
