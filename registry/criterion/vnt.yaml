description: "GNM's and ViNT's published objective (visualnav-transformer): a weighted distance MSE plus the action MSE of the samples whose goal is in range."
params:
  alpha: weight of the temporal-distance loss against the action loss
  min_action_distance: goal offsets at or below it carry no action loss
  max_action_distance: goal offsets at or above it carry no action loss
