# ViNT at CPU size on the embedded data: timm's test EfficientNet, a 2-layer transformer.
extends: ../../cpu.yaml
name: vint
policy: {name: vint}
model: {backbone: test_efficientnet, obs_encoding_size: 64, mha_num_attention_heads: 4, mha_num_attention_layers: 2,
        image_size: [36, 48]}
train: {epochs: 8, batch_size: 64, warmup_epochs: 1}
