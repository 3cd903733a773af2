# GNM at CPU size on the embedded data: a tiny MobileNetV2, published loss and optimiser.
extends: ../../cpu.yaml
name: gnm
policy: {name: gnm}
model: {backbone: mobilenetv2_050, obs_encoding_size: 128, goal_encoding_size: 128, image_size: [36, 48]}
train: {epochs: 8, batch_size: 64}
