description: The procedural social-navigation dataset (5 scenarios), generated on first use into $N2N_CACHE/datasets/synthetic-<hash>.
params:
  episodes_per_scenario: episodes the generator records per scenario
  seed: generator seed (and the seed of random goals)
  image_size: '[H, W] the frames are rendered at'
  noise: pose noise of the generator
  root: 'where the dataset is generated; null: $N2N_CACHE/datasets/synthetic-<hash of the generator params>'
  context: 'n: past frames I_{t-n}..I_t, future frames and waypoints I_{t+1}..I_{t+n}'
  stride: 'source frames per 0.5 s step (2 Hz); null: from dataset.yaml''s fps (4 Hz -> 2, 2 Hz -> 1)'
  normalize: divide waypoints by metric_waypoint_spacing * stride, as GNM does
  goal: 'beyond: the pose k steps ahead, k uniform in n+1..goal_max_offset; horizon: the last future waypoint; random: k in 1..goal_max_offset'
  goal_max_offset: 'steps from t; null: 4*context for beyond (20 at n=5, as GNM), context for random'
  action_horizon: 'A: future_actions holds t+1..t+A, edge-padded past the trajectory end; null: context'
  strict: 'true: trajectories with problems are an error instead of skipped'
  metric_waypoint_spacing: metres per source frame; overrides dataset.yaml's
  split_dir: 'folder holding <split>/traj_names.txt; null: DIR/data_splits'
  cache_frames: decode every frame once into a uint8 memmap under $N2N_CACHE/frames
  workers: 'generator processes; 0: up to 4'
  val_fraction: 'share of each scenario''s train trajectories carved into validation (seeded by seed); 0: none'
