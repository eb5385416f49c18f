# SLURM cluster: hydra/launcher=slurm (submitit). One CPU per job; adjust partition,
# time and memory to your cluster, e.g. hydra.launcher.partition=cpu.
# For sweeps across machines, point tracking.uri at a shared `mlflow server`.
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 1
tasks_per_node: 1
mem_gb: 4
nodes: 1
array_parallelism: 64
name: cps_bench
