description: the embedded simulator's template narrations, from its ground truth (synthetic data only)
params:
  noise: 0.0
  seed: 0
