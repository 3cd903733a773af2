description: CPU-sized strided conv encoder, random init, no weights needed.
params:
  channels: [16, 32, 64, 64]
  out_dim: 64
  image_size: null
  pretrained: null
  frozen: false
