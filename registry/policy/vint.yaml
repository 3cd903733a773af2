description: "ViNT (Shah et al. 2023): per-frame EfficientNet-B0 tokens and a goal token from [current frame, goal image], 4-layer transformer; one train stage."
params: {}
