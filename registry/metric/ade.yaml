description: Average displacement error, metres (mean over the predicted waypoints of the Euclidean error).
params: {}
