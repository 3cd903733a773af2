# What `size: NAME` selects for every policy, under the policy's own sections for that size
# (`Policy.tiny`): `size: tiny` (experiments/cpu.yaml) trains on a CPU in minutes. The layer sits
# over the policy's defaults and under the experiment file, so a file or an override still wins.
tiny:
  data:
    image_size: [36, 48]        # small frames keep CPU training in minutes
  trainer:
    accelerator: cpu
