description: The procedural social-navigation dataset (5 scenarios), generated on first use into $N2N_CACHE/datasets/synthetic-<hash>.
params:
  episodes_per_scenario: 8
  seed: 0                       # generator seed (and the seed of random goals)
  image_size: [72, 96]          # [H, W] the frames are rendered at
  noise: 0.0                    # pose noise of the generator
  root: null                    # null: $N2N_CACHE/datasets/synthetic-<hash of the generator params>
  context: 5
  stride: null                  # null: from the generated fps (2 Hz -> 1)
  normalize: false
  goal: beyond
  goal_max_offset: null
  action_horizon: null
  strict: false
  metric_waypoint_spacing: null
  split_dir: null
  cache_frames: true
  workers: 0                    # generator processes; 0: up to 4
