description: Average orientation error (CityWalker), radians - arccos(cos_sim(pred_k, gt_k)) per waypoint vector from the current pose.
params:
  min_gt_norm: 'metres; samples whose final true waypoint is <= this are excluded (CityWalker''s test code keeps > 1 m); 0 keeps all'
  reduce: mean over waypoints (n2n, Narrate2Nav); max is what CityWalker's UrbanNav test code takes
