# The study (docs/results.md): can the variants be told apart? The demo's data and matched budget
# (matched.yaml: 12 episodes per scenario, at most 1280 steps a stage, patience 4), 3 seeds,
# Narrate2Nav and its ablations, the beyond-the-paper waypoint-dropout Teacher, and the four
# baselines. CPU-sized; experiments/sweeps/science_gpu.yaml is the GPU one.
#   n2n sweep experiments/sweeps/science.yaml --out runs/science
#   n2n compare runs/science --reference narrate2nav --out runs/science/report
extends: matched.yaml
name: science
seeds: [0, 1, 2]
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
