# @package _global_
# Attack detection and the resilient response: every controller without a detector, with
# `detector=cusum detector.response=model` and with `detector=cusum detector.response=isolate`
# (the detector calibrated per run for detector.far on attack-free training-seed episodes),
# x seeds 0-4, 16 evaluation episodes per scenario (the runs without a detector as seed sets,
# seeds=[0,1,2,3,4]; a detector calibrates per seed, so those run one job per seed); the held-out suite adds the attacks that
# know the defender (stealthy, stealthy_act, covert). Baselines: fixed PID (manual and SIMC
# gains), fixed MPC, adaptive, Koopman (first: a sweep cut short keeps its references);
# trained: RL-PID and RL-MPC with PPO and reward=lya.
#   python -m cps_bench.run -m experiment=resilient hydra/launcher=joblib
# The report (<sweep dir>/report/) pairs each run with its no-detector twin (same
# controller and seed, hence the same evaluation draws): kpis.md "Detection" section
# (with the isolation accuracy of the isolate runs), detection.csv, roc_cusum.png.
defaults:
  - override /hydra/sweeper: grids

eval:
  episodes: 16
  heldout: [fdi_strong, drift_fast, fdi_long, drift_act, noise_act, dos_act, fdi_act, replay,
            stealthy, stealthy_act, covert]

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller}", algo: none, detector: none, seeds: "[0,1,2,3,4]"}
      - {controller: pid, controller.tuning: simc, algo: none, detector: none, seeds: "[0,1,2,3,4]"}
      - {controller: "${cps_bench.choices:controller}", algo: none, detector: cusum,
         detector.response: "model,isolate", seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, detector: cusum,
         detector.response: "model,isolate", seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ppo, reward: lya, detector: none, seeds: "[0,1,2,3,4]"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ppo, reward: lya, detector: cusum,
         detector.response: "model,isolate", seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/resilient/${now:%Y-%m-%d_%H-%M-%S}
    # a seed set (no detector) holds its seeds in seed_<k>/; a job with a detector is one seed
    subdir: ${hydra.job.num}_${controller.name}_${algo.name}_${detector.name}-${detector.response}_s${seed}

tracking:
  experiment: resilient
