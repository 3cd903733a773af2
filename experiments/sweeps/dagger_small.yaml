# The DAgger comparison cut to what 2 shared CPU cores run in about half an hour (docs/dagger.md
# reports it): Narrate2Nav only, 3 seeds, 2 rounds of 1 rollout per scenario and 1 validation
# episode per scenario, one rollout process per run (the sweep runs two at a time); the training stages are the demo's (reused by hash from its store).
#   n2n sweep experiments/sweeps/dagger_small.yaml --out runs/demo
# experiments/sweeps/dagger.yaml is the full comparison (five policies, 3 seeds).
extends: dagger.yaml
name: dagger_small
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=12, dagger.iterations=2, dagger.episodes=1, dagger.val_episodes=1, dagger.workers=1]
variants:
  narrate2nav: {experiment: ../narrate2nav.yaml}
  narrate2nav_bc: {experiment: ../ablations/dagger.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  narrate2nav_dagger: {experiment: ../ablations/dagger.yaml}
