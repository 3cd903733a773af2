# GNM at its published size (visualnav-transformer's train/config/gnm.yaml): MobileNetV2 encoders,
# 1024-d encodings, 64x85 inputs; the network's defaults, so the model section stays empty. GPU.
extends: published.yaml
name: paper-gnm
policy: {name: gnm}
