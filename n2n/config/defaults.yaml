# Every experiment starts from these values, then its policy's defaults (n2n/policies/), then the
# experiment file. Plugin slots take their plugin's defaults from its signature.
name: experiment
description: ""
seed: 0
policy:
  name: narrate2nav
data:
  name: synthetic
eval:
  split: test
  batch_size: 64
  metrics: [ade, fde, aoe, collision]
trainer:
  accelerator: auto
  devices: 1
  strategy: auto
  num_nodes: 1
  precision: 32-true
  gradient_clip_val: null
logger:
  csv: {}
  wandb: null
  tensorboard: null
