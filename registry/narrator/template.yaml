description: the embedded simulator's template narrations, from its ground truth (synthetic data only)
params:
  noise: probability of a perturbed fact in a narration (0 keeps them true)
  seed: seed of that noise
