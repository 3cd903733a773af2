description: Fully connected MLP from the ctx token to n x 2 waypoints.
params:
  hidden: [256, 128]
  dropout: 0.0
