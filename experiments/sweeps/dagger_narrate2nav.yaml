# The Narrate2Nav rows of experiments/sweeps/dagger.yaml alone, at its full rounds
# (experiments/dagger/rounds.yaml: 3 rounds of 2 rollouts per scenario, 2 validation episodes per
# scenario): behaviour cloning as trained, the beta = 1 control and DAgger, 3 seeds. The
# fine-tuned Students are the study's (experiments/sweeps/study.yaml), reused by hash.
#   n2n sweep experiments/sweeps/dagger_narrate2nav.yaml --out runs/dagger_full
extends: dagger.yaml
name: dagger
seeds: [0, 1, 2]
variants:
  narrate2nav: {experiment: ../narrate2nav.yaml}
  narrate2nav_bc: {experiment: ../ablations/dagger.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  narrate2nav_dagger: {experiment: ../ablations/dagger.yaml}
