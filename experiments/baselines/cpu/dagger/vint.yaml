# vint at CPU size with DAgger after its training stage (docs/dagger.md); that stage is the plain
# card's (experiments/baselines/cpu/vint.yaml), reused by hash.
extends: [../vint.yaml, ../../../dagger/rounds.yaml]
name: vint_dagger
stages: [train, dagger, eval]
