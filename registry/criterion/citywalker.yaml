description: "CityWalker's published objective: L1 on the waypoints, BCE on arrival, a direction (cosine) term and an MSE on the predicted future frames' features."
params:
  direction_loss_weight: weight of the direction (1 - cosine) term
  feature_loss_weight: weight of the future-feature MSE
  arrived_threshold: a goal at most this many steps past the last waypoint counts as arrived
  input_noise: Gaussian noise on the past positions, in normalised units
