# ViNT at its published size (train/config/vint.yaml): EfficientNet-B0 tokens, 512-d, a 4-layer
# transformer, 64x85 inputs; the network's defaults. GPU.
extends: published.yaml
name: paper-vint
policy: {name: vint}
