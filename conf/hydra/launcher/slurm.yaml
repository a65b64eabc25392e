# A sweep as SLURM jobs through submitit: `placechange -m hydra/launcher=slurm
# hydra.launcher.partition=gpu nuisance.tn=10,30,50` (needs `pip install -e .[launchers]`; run
# from a login node that shares the file system). One job per sweep point; the job's GPUs are
# its devices, and the place axis is sharded over them (compute.shard=auto). Several nodes per
# job: nodes > 1, tasks_per_node = GPUs, and compute.distributed=true (docs/scaling.md).
defaults:
  - submitit_slurm

partition: null  # the cluster's partition (queue) name
timeout_min: 60
cpus_per_task: 8  # feature extraction and the host-side stages use the cores
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 32
nodes: 1
