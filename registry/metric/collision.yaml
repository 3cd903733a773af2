description: Fraction of predictions with a waypoint within radius of a pedestrian's true position at the same step (needs pedestrians.npz).
params:
  radius: metres between the predicted waypoint and the pedestrian's centre
