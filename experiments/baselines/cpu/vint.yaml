# ViNT at CPU size (ViNTPolicy.tiny: timm's test EfficientNet, a 2-layer transformer) on the embedded data.
extends: ../../cpu.yaml
name: vint
policy: {name: vint}
train: {epochs: 8, batch_size: 64, warmup_epochs: 1}
