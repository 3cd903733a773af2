# NoMaD at CPU size on the embedded data: 8 denoised waypoints (scored on the first 5), 10 DDPM steps.
extends: ../../cpu.yaml
name: nomad
policy: {name: nomad}
data: {action_horizon: 8}
model: {backbone: test_efficientnet, encoding_size: 64, mha_num_attention_heads: 4, mha_num_attention_layers: 2,
        down_dims: [16, 32, 64], diffusion_step_embed_dim: 32, image_size: [36, 48], sample_seed: 0}
train: {epochs: 8, batch_size: 64, lr: 1.0e-3, warmup_epochs: 1}
