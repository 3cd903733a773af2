# GNM at its published size (visualnav-transformer's train/config/gnm.yaml): MobileNetV2 encoders,
# 1024-d encodings, 64x85 inputs; the network's defaults, so the model section stays empty. GPU.
name: paper-gnm
policy: {name: gnm}
data:
  name: synthetic
  image_size: [120, 160]
  context: 5
trainer:
  accelerator: gpu
