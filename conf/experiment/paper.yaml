# @package _global_
# The paper's study on the default benchmark: RL-PID and RL-MPC x PPO and DDPG x the four
# rewards (80 trained runs), plus the baselines (fixed PID with manual and with SIMC gains,
# fixed MPC, adaptive, Koopman), the tuned constants (PID, MPC), the clock canary (mpc_clock)
# and the oracle (the MPC with the true output and plant model, no attack on its loop: the
# reference of the optimality gap), x seeds 0-4, at the default budgets; 16 evaluation
# episodes per scenario. Each configuration is one job of the seed set 0-4 (seeds=[0,1,2,3,4]:
# the five seeds trained and evaluated together in one process, each with its own job dir
# seed_<k> and MLflow run; 25 jobs, 125 runs). A configuration alone, one seed: its overrides with seed=<k>.
# The grids name the registry's options (${cps_bench.choices:<kind>[,<flag>]}: every registered
# controller, the tunable ones, the training algorithms, every reward), so a registered
# component joins the study without an edit here.
#   python -m cps_bench.run -m experiment=paper hydra/launcher=joblib
defaults:
  - override /hydra/sweeper: grids

eval:
  episodes: 16

hydra:
  sweeper:
    # baselines first: a sweep cut short still has the references of its pairs;
    # hydra.sweeper.reverse=true launches the longest sets (RL-MPC/DDPG) first instead
    grids:
      - {controller: "${cps_bench.choices:controller}", algo: none, seeds: "[0,1,2,3,4]"}
      - {controller: pid, controller.tuning: simc, algo: none, seeds: "[0,1,2,3,4]"}
      # the tuned constants (the best constant parameters on the training draws) and the
      # clock canary (the tuned MPC with w_du scheduled in time alone): the references that
      # tell adaptation from tuning, and a task a clock can win from one it cannot
      - {controller: "${cps_bench.choices:controller,tunable}", controller.tuning: tuned, algo: none, seeds: "[0,1,2,3,4]"}
      - {controller: mpc, controller.tuning: clock, algo: none, seeds: "[0,1,2,3,4]"}
      - {controller: mpc, controller.oracle: true, algo: none, seeds: "[0,1,2,3,4]"}  # the bound
      - seeds: "[0,1,2,3,4]"
        controller: ${cps_bench.choices:controller,tunable}
        algo: ${cps_bench.choices:algo,trains}
        reward: ${cps_bench.choices:reward}
  sweep:
    dir: multirun/paper/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: paper
