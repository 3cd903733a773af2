description: Learned positional table P (the paper's choice).
params:
  d_model: token width, set by the model (model.d_model)
  max_len: longest token sequence
