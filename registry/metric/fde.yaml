description: Final displacement error, metres (Euclidean error of the last predicted waypoint).
params: {}
