# The study (docs/results.md): can the variants be told apart? A larger embedded dataset than the
# quickstart (10 episodes per scenario, 50 in all), 3 seeds, Narrate2Nav and its ablations, the
# beyond-the-paper waypoint-dropout Teacher, and the four baselines; every Student (fine-tuning)
# and every baseline trains 4 epochs on the same data (the Teacher 4, pretraining 3 more).
# CPU-sized, to finish within about an hour on 2 cores; experiments/sweeps/science_gpu.yaml is the
# GPU one.
#   n2n sweep experiments/sweeps/science.yaml --out runs/science
#   n2n compare runs/science --reference narrate2nav --out runs/science/report
name: science
base: ../narrate2nav.yaml
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=10]
variants:   # the headline rows first, so a cut-short study still compares them
  narrate2nav: {experiment: ../narrate2nav.yaml, overrides: &n2n [teacher.epochs=4, pretrain.epochs=3, finetune.epochs=4]}
  gnm: {experiment: ../baselines/cpu/gnm.yaml, overrides: &base [train.epochs=4]}
  vint: {experiment: ../baselines/cpu/vint.yaml, overrides: *base}
  nomad: {experiment: ../baselines/cpu/nomad.yaml, overrides: *base}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml, overrides: *base}
  no_text: {experiment: ../ablations/no_text.yaml, overrides: *n2n}
  no_pretrain: {experiment: ../ablations/no_pretrain.yaml, overrides: *n2n}
  waypoint_dropout: {experiment: ../ablations/waypoint_dropout.yaml, overrides: *n2n}
  fusion_interleaved: {experiment: ../ablations/fusion_interleaved.yaml, overrides: *n2n}
  fusion_grouped: {experiment: ../ablations/fusion_grouped.yaml, overrides: *n2n}
  pos_sinusoidal: {experiment: ../ablations/pos_sinusoidal.yaml, overrides: *n2n}
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
