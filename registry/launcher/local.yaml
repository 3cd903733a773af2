description: 'On this machine: one run per visible GPU in parallel; on CPU sequential in this process, or `parallel` worker processes sharing the cores.'
params:
  parallel: 'parallel runs: with GPUs a cap (null: one per visible GPU); on CPU the number of worker processes (null or 1: in this process)'
