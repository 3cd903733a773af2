# What the baselines' published-size experiments share: 120x160 synthetic frames (each network
# resizes them to its own input: GNM/ViNT/NoMaD 64x85, CityWalker 350x630) and GPU training. A
# baseline's CPU variant is experiments/cpu.yaml with its policy named (its `tiny`, no file), or
# experiments/baselines/cpu/ where its CPU epochs are written.
data:
  name: synthetic
  image_size: [120, 160]
trainer:
  accelerator: gpu
