description: SLURM job arrays through submitit (its local executor when no SLURM is found).
params:
  folder: submitit
  partition: null
  timeout_min: 240
  gpus_per_node: 1
  tasks_per_node: 1
  cpus_per_task: 8
  mem_gb: null
  array_parallelism: 64
  cluster: null       # null = auto (slurm if available, else local); "local" or "debug" to force
  additional: null
