# NoMaD at CPU size (NoMaDPolicy.tiny) on the embedded data: 8 denoised waypoints (scored on the first 5), 10 DDPM steps.
# lr 3e-3 (the published 1e-4 is for batches of 256 and many more steps): on the demo data, with
# batches of 64, validation ADE reached 0.47 m in 600 steps at 3e-3 against 0.57 m at 1e-3.
# Validation samples one path a sample (10 denoising steps) every epoch, as every other policy validates.
# Batches of 32 with 8 (noise, timestep) draws per encoded sample (docs/baselines.md, "Noise
# samples"): the same U-Net rows a step as 64 x 4 at half the encoder work. On the demo data (seed
# 0) it stopped at 1026 steps with test ADE 0.396 m; 64 x 1 (the card before) ran to the 1280-step
# cap for 0.426 m, and 64 x 4 stopped at 837 steps for 0.384 m with twice the encoder work a step.
extends: ../../cpu.yaml
name: nomad
policy: {name: nomad}
data: {action_horizon: 8}
model: {sample_seed: 0}
train: {epochs: 40, batch_size: 32, lr: 3.0e-3, warmup_epochs: 1, noise_samples: 8}
