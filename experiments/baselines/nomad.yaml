# NoMaD at its published size (train/config/nomad.yaml): EfficientNet-B0 with GroupNorm, 256-d
# tokens, a 1-D U-Net over 8 waypoints (scored on the first 5), 10 DDPM steps; the network's defaults. GPU.
extends: published.yaml
name: paper-nomad
policy: {name: nomad}
data: {action_horizon: 8}
