description: Separate action and observation tokens in time order a_1, o_1, a_2, o_2, ...
params:
  d_model: token width, set by the model (model.d_model)
  has_actions: whether action tokens exist (the Teacher), set by the model
