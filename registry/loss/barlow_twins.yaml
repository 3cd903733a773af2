description: Barlow Twins redundancy reduction between two batch-standardised embeddings (no parameters).
params:
  lambd: 0.0051
  eps: 1.0e-5
  scale: 1.0
