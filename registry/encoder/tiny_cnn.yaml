description: CPU-sized strided conv encoder, random init, no weights needed.
params:
  channels: output channels of each strided conv layer
  out_dim: feature width per frame
  image_size: resize frames to this size; null keeps the data's image size
  pretrained: 'null: random init; a local state_dict file'
  frozen: 'true: the weights are not trained'
