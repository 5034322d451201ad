# @package hydra.launcher
# SLURM through hydra-submitit-launcher: one job per (row, seed) of an experiment sweep.
#
#   pipeline sweep experiment=policy_improvement run_dir=R hydra/launcher=slurm \
#       hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=4 hydra.launcher.timeout_min=600
#
# Every field of submitit's SlurmLauncher can be set the same way (account, qos, constraint,
# additional_parameters={...}, setup=[...] for module loads / conda activation). A job runs
# label / finetune / evaluate of its row and seed on one node; the launching process waits
# for them all, then writes the report. submitit's logs: <sweep dir>/.submitit/<job id>/.
defaults:
  - submitit_slurm

partition: null
account: null
qos: null
timeout_min: 240
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
array_parallelism: 64
name: stressdream-${experiment.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
