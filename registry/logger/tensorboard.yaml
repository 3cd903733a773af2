description: TensorBoard event files under <stage folder>/tensorboard (pip install 'n2n[tensorboard]').
params:
  log_graph: 'true: also log the model graph'
