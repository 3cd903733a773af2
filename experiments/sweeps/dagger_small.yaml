# The DAgger comparison (experiments/sweeps/dagger.yaml: the five policies x 3 seeds, three rows each)
# cut to what 2 CPU cores run in about half an hour after the study (docs/dagger.md reports it):
# 2 rounds of 1 rollout per scenario and 1 validation episode per scenario, one rollout process per
# run (the sweep runs two at a time); the training stages are the study's (experiments/sweeps/
# study.yaml), reused by hash from its store.
#   n2n sweep experiments/sweeps/dagger_small.yaml --out runs/demo
extends: dagger.yaml
name: dagger_small
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=12, dagger.iterations=2, dagger.episodes=1, dagger.val_episodes=1, dagger.workers=1]
