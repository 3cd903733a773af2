# The study (docs/results.md): can the variants be told apart? A larger embedded dataset than the
# the quickstart's CPU experiments (12 episodes per scenario, 60 in all: the demo's data), 3 seeds, Narrate2Nav and its ablations, the
# beyond-the-paper waypoint-dropout Teacher, and the four baselines. Every stage of every variant
# trains under the demo's matched budget (docs/runner.md, "Budgets and convergence"): it stops on
# its validation plateau (patience 4), at most 1280 optimiser steps, and its artifact is the best
# validation's. CPU-sized; experiments/sweeps/science_gpu.yaml is the GPU one.
#   n2n sweep experiments/sweeps/science.yaml --out runs/science
#   n2n compare runs/science --reference narrate2nav --out runs/science/report
name: science
base: ../narrate2nav.yaml
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=12]
budget: {steps: 1280, patience: 4}   # the same cap and patience for every stage of every variant
variants:   # the headline rows first, so a cut-short study still compares them
  narrate2nav: {experiment: ../narrate2nav.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml}
  vint: {experiment: ../baselines/cpu/vint.yaml}
  nomad: {experiment: ../baselines/cpu/nomad.yaml}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml}
  no_text: {experiment: ../ablations/no_text.yaml}
  no_pretrain: {experiment: ../ablations/no_pretrain.yaml}
  waypoint_dropout: {experiment: ../ablations/waypoint_dropout.yaml}
  fusion_interleaved: {experiment: ../ablations/fusion_interleaved.yaml}
  fusion_grouped: {experiment: ../ablations/fusion_grouped.yaml}
  pos_sinusoidal: {experiment: ../ablations/pos_sinusoidal.yaml}
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
