description: "CityWalker (Liu et al. 2025): frozen DINOv2 over past frames, past positions and a target coordinate, transformer, waypoints and arrival; one train stage."
params: {}
