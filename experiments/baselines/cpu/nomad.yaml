# NoMaD at CPU size (NoMaDPolicy.tiny) on the embedded data: 8 denoised waypoints (scored on the first 5), 10 DDPM steps.
# lr 3e-3 (the published 1e-4 is for batches of 256 and many more steps): on the demo data, with
# batches of 64, validation ADE reached 0.47 m in 600 steps at 3e-3 against 0.57 m at 1e-3.
# Validation samples one path a sample (10 denoising steps) every epoch, as every other policy validates.
# noise_samples 4: four (noise, timestep) draws per encoded sample (docs/baselines.md, "Noise samples"):
# on the demo data (seed 0) it stopped at 837 steps with test ADE 0.384 m, against 1280 steps and
# 0.426 m with one draw, at about 1.1x the cost a step.
extends: ../../cpu.yaml
name: nomad
policy: {name: nomad}
data: {action_horizon: 8}
model: {sample_seed: 0}
train: {epochs: 40, batch_size: 64, lr: 3.0e-3, warmup_epochs: 1, noise_samples: 4}
