description: Barlow Twins redundancy reduction between two batch-standardised embeddings (no parameters).
params:
  lambd: weight of the off-diagonal (redundancy) terms
  eps: added to the batch standard deviation before dividing
  scale: factor on the whole loss
