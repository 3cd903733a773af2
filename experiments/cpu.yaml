# What every CPU-sized experiment shares: the embedded dataset at small frames, CPU training.
data:
  name: synthetic
  episodes_per_scenario: 8
  image_size: [36, 48]        # small frames keep CPU training in minutes
  context: 5
trainer:
  accelerator: cpu
