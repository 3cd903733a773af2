# CityWalker at CPU size on the embedded data: timm's test ViT as the frozen image encoder.
extends: ../../cpu.yaml
name: citywalker
policy: {name: citywalker}
model: {encoder: test_vit, encoder_image_size: [64, 64], num_heads: 4, num_layers: 2}
train: {epochs: 8, batch_size: 64}
