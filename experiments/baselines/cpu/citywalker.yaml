# CityWalker at CPU size (CityWalkerPolicy.tiny: timm's test ViT as the frozen image encoder) on the embedded data.
extends: ../../cpu.yaml
name: citywalker
policy: {name: citywalker}
train: {epochs: 8, batch_size: 64}
