description: Average orientation error (CityWalker), radians - arccos(cos_sim(pred_k, gt_k)) per waypoint vector from the current pose.
params:
  min_gt_norm: 1.0   # metres; samples whose final true waypoint is <= this are excluded (CityWalker's test code: > 1 m kept); 0 keeps all
  reduce: mean       # mean over waypoints (n2n, Narrate2Nav); max is what CityWalker's UrbanNav test code takes
