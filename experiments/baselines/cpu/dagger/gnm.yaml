# gnm at CPU size with DAgger after its training stage (docs/dagger.md); that stage is the plain
# card's (experiments/baselines/cpu/gnm.yaml), reused by hash.
extends: [../gnm.yaml, ../../../dagger/rounds.yaml]
name: gnm_dagger
stages: [train, dagger, eval]
