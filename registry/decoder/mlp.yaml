description: Fully connected MLP from the ctx token to n x 2 waypoints.
params:
  d_model: input width, set by the model (model.d_model)
  horizon: waypoints predicted, set by the model (the dataset's context)
  hidden: widths of the hidden layers
  dropout: dropout after each hidden layer
