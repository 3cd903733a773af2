description: All action tokens, then all observation tokens a_1..a_n, o_1..o_n.
params:
  d_model: token width, set by the model (model.d_model)
  has_actions: whether action tokens exist (the Teacher), set by the model
