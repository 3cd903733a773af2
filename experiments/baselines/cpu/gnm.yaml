# GNM at CPU size (GNMPolicy.tiny: a tiny MobileNetV2) on the embedded data, published loss and optimiser.
extends: ../../cpu.yaml
name: gnm
policy: {name: gnm}
train: {epochs: 8, batch_size: 64}
