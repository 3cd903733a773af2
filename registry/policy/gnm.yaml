description: "GNM (Shah et al. 2023): stacked-frame MobileNetV2 observation and goal-image encoders, distance and action heads; one train stage."
params: {}
