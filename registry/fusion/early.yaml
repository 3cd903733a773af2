description: One token per state, z_k = f_s(a_k, o_k), an MLP into a shared latent space (the paper's choice).
params:
  d_model: token width, set by the model (model.d_model)
  has_actions: whether action tokens exist (the Teacher), set by the model
  hidden_mult: hidden width of f_s as a multiple of d_model
