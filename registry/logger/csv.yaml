description: CSV metrics under <stage folder>/logs/metrics.csv (always on; n2n compare reads it).
params:
  flush_logs_every_n_steps: steps between writes of metrics.csv
