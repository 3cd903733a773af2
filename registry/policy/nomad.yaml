description: "NoMaD (Sridhar et al. 2024): ViNT encoders with GroupNorm and goal masking, a 1-D U-Net denoising 8 waypoints (DDPM, 10 steps); scored on its first 5; one train stage."
params: {}
