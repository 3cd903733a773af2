description: A dataset folder in the GNM/ViNT/NoMaD layout (<traj>/N.jpg + traj_data.pkl, data_splits/), plus optional n2n extras.
params:
  root: ???                     # required: the dataset folder
  context: 5                    # n: past frames I_{t-n}..I_t, future frames and waypoints I_{t+1}..I_{t+n}
  stride: 1                     # source frames between consecutive samples (2 turns 4 Hz data into 2 Hz)
  normalize: false              # divide waypoints by metric_waypoint_spacing * stride, as GNM does
  goal: horizon                 # horizon: the last future waypoint; random: a future pose within goal_max_offset steps
  goal_max_offset: null         # null: context
  image_size: null              # [H, W] to resize frames on load; null keeps them as stored
  strict: false                 # true: trajectories with problems are an error instead of skipped
  metric_waypoint_spacing: null # metres per source frame; overrides dataset.yaml's
  split_dir: null               # folder holding <split>/traj_names.txt; null: DIR/data_splits[/<name>]
  cache_frames: true            # decode every frame once into a uint8 memmap under $N2N_CACHE/frames
  seed: 0                       # seed of random goals
