description: SLURM job arrays through submitit (its local executor when no SLURM is found).
params:
  folder: submitit's logs and pickles, under the sweep's output folder
  partition: 'SLURM partition; null: the cluster''s default'
  timeout_min: SLURM time limit per job, minutes
  gpus_per_node: GPUs per job
  tasks_per_node: tasks (DDP ranks) per job
  cpus_per_task: CPU cores per task
  mem_gb: 'memory per job in GB; null: the cluster''s default'
  array_parallelism: jobs of the array running at once
  cluster: 'null: slurm if available, else local; local or debug to force one'
  additional: extra sbatch options as a mapping
