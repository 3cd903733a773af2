# nomad at CPU size with DAgger after its training stage (docs/dagger.md); that stage is the plain
# card's (experiments/baselines/cpu/nomad.yaml), reused by hash.
extends: [../nomad.yaml, ../../../dagger/rounds.yaml]
name: nomad_dagger
stages: [train, dagger, eval]
