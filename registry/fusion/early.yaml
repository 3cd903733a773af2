description: One token per state, z_k = f_s(a_k, o_k), an MLP into a shared latent space (the paper's choice).
params:
  hidden_mult: 2
