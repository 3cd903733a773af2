# NoMaD at its published size (train/config/nomad.yaml): EfficientNet-B0 with GroupNorm, 256-d
# tokens, a 1-D U-Net over 8 waypoints (scored on the first 5), 10 DDPM steps; the network's defaults. GPU.
name: paper-nomad
policy: {name: nomad}
data:
  name: synthetic
  image_size: [120, 160]
  context: 5
  action_horizon: 8
trainer:
  accelerator: gpu
