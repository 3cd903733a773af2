description: "NoMaD's published objective: the distance MSE on goal-conditioned samples plus the masked diffusion noise MSE, each goal masked at random."
params:
  goal_mask_prob: probability that a sample's goal is masked (the exploration mode)
  alpha: weight of the temporal-distance loss against the diffusion loss
  min_action_distance: goal offsets at or below it carry no diffusion loss
  max_action_distance: goal offsets at or above it carry no diffusion loss
  noise_samples: (noise, timestep) draws per encoded sample, each denoised by the U-Net (1 is the published loss)
