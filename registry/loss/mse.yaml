description: Mean squared error between predicted and true waypoints.
params: {}
