# Does DAgger close the closed-loop gap (docs/dagger.md)? The demo's five policies (its data, stage
# budget and launcher: experiments/sweeps/quickstart.yaml), 3 training seeds, three rows each:
#   <policy>         behaviour cloning as trained (the demo's runs, reused by hash);
#   <policy>_bc      the dagger stage with beta = 1 throughout: the same rounds, rollouts, simulator
#                    steps and optimiser steps, on the expert's own states (the matched control);
#   <policy>_dagger  the dagger stage: beta 0.5, 0.25, 0.125 (experiments/dagger/rounds.yaml).
# The dagger stages keep their own budget (100 optimiser steps a round, 3 rounds); the sweep's
# applies to the training stages before them, so they are the demo's.
#   n2n sweep experiments/sweeps/dagger.yaml --out runs/demo
#   n2n sim runs/demo --episodes 10 --expert --parallel 2 --threads 1
#   n2n compare runs/demo --reference narrate2nav --out runs/demo/dagger
extends: quickstart.yaml
name: dagger
seeds: [0, 1, 2]
variants:
  narrate2nav: {experiment: ../narrate2nav.yaml}
  narrate2nav_bc: {experiment: ../ablations/dagger.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  narrate2nav_dagger: {experiment: ../ablations/dagger.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml}
  gnm_bc: {experiment: ../baselines/cpu/dagger/gnm.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  gnm_dagger: {experiment: ../baselines/cpu/dagger/gnm.yaml}
  vint: {experiment: ../baselines/cpu/vint.yaml}
  vint_bc: {experiment: ../baselines/cpu/dagger/vint.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  vint_dagger: {experiment: ../baselines/cpu/dagger/vint.yaml}
  nomad: {experiment: ../baselines/cpu/nomad.yaml}
  nomad_bc: {experiment: ../baselines/cpu/dagger/nomad.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  nomad_dagger: {experiment: ../baselines/cpu/dagger/nomad.yaml}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml}
  citywalker_bc: {experiment: ../baselines/cpu/dagger/citywalker.yaml, overrides: [dagger.beta=1.0, dagger.beta_decay=1.0]}
  citywalker_dagger: {experiment: ../baselines/cpu/dagger/citywalker.yaml}
