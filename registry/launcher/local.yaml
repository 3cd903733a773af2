description: Sequential in this process on CPU, or one run per visible GPU in parallel.
params:
  parallel: 'cap on parallel runs (GPUs); null: one per visible GPU'
