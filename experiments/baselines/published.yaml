# What the baselines' published-size experiments share: 120x160 synthetic frames (each network
# resizes them to its own input: GNM/ViNT/NoMaD 64x85, CityWalker 350x630) and GPU training. Their
# CPU variants are experiments/baselines/cpu/ (or any of these with `size=tiny`).
data:
  name: synthetic
  image_size: [120, 160]
trainer:
  accelerator: gpu
