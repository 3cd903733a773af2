# citywalker at CPU size with DAgger after its training stage (docs/dagger.md); that stage is the plain
# card's (experiments/baselines/cpu/citywalker.yaml), reused by hash.
extends: [../citywalker.yaml, ../../../dagger/rounds.yaml]
name: citywalker_dagger
stages: [train, dagger, eval]
