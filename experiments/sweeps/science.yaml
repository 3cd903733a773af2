# The study (docs/results.md): can the variants be told apart? A larger embedded dataset than the
# quickstart (12 episodes per scenario, 60 in all), 3 seeds, Narrate2Nav and its ablations, the
# beyond-the-paper waypoint-dropout Teacher, and the four baselines; every student and baseline
# trains 8 epochs on the same data. CPU-sized; experiments/sweeps/science_gpu.yaml is the GPU one.
#   n2n sweep experiments/sweeps/science.yaml --out runs/science
#   n2n compare runs/science --reference narrate2nav --out runs/science/report
name: science
base: ../narrate2nav.yaml
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=12]
variants:
  narrate2nav: {experiment: ../narrate2nav.yaml}
  no_text: {experiment: ../ablations/no_text.yaml}
  no_pretrain: {experiment: ../ablations/no_pretrain.yaml}
  fusion_interleaved: {experiment: ../ablations/fusion_interleaved.yaml}
  fusion_grouped: {experiment: ../ablations/fusion_grouped.yaml}
  pos_sinusoidal: {experiment: ../ablations/pos_sinusoidal.yaml}
  waypoint_dropout: {experiment: ../ablations/waypoint_dropout.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml}
  vint: {experiment: ../baselines/cpu/vint.yaml}
  nomad: {experiment: ../baselines/cpu/nomad.yaml}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml}
launcher: {name: local}
