description: A dataset folder in the GNM/ViNT/NoMaD layout (<traj>/N.jpg + traj_data.pkl, data_splits/), plus optional n2n extras.
params:
  root: the dataset folder (required)
  context: 'n: past frames I_{t-n}..I_t, future frames and waypoints I_{t+1}..I_{t+n}'
  stride: source frames between consecutive samples (2 turns 4 Hz data into 2 Hz)
  normalize: divide waypoints by metric_waypoint_spacing * stride, as GNM does
  goal: 'horizon: the last future waypoint; random: a future pose within goal_max_offset steps'
  goal_max_offset: 'furthest random goal in steps; null: context'
  image_size: '[H, W] to resize frames on load; null keeps them as stored'
  strict: 'true: trajectories with problems are an error instead of skipped'
  metric_waypoint_spacing: metres per source frame; overrides dataset.yaml's
  split_dir: 'folder holding <split>/traj_names.txt; null: DIR/data_splits[/<name>]'
  cache_frames: decode every frame once into a uint8 memmap under $N2N_CACHE/frames
  seed: seed of random goals
