"""Hydra sweeper plugin of cps_bench: the union of several Cartesian grids."""
