# Local parallel jobs with joblib: one process per core, one torch thread per job
# (threads=1 is the default of every job). Same as hydra/launcher=joblib.
defaults:
  - joblib

n_jobs: -1        # all cores
backend: loky
