# What every CPU-sized experiment shares: its policy's `tiny` size (the policy's own `tiny`
# sections over n2n/config/sizes.yaml: 36x48 frames, CPU training) on the embedded dataset at the
# generator's defaults (n2n/sim/defaults.py: 8 episodes a scenario). Any experiment becomes its
# CPU variant the same way: `n2n run EXP size=tiny`.
size: tiny
