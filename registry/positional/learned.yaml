description: Learned positional table P (the paper's choice).
params:
  max_len: 64
