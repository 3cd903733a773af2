# The main job (make demo): Narrate2Nav, its ablations, the from-scratch Student and the field's
# baselines (CPU-sized GNM, ViNT, NoMaD), 2 seeds, on CPU. The baselines train 3 epochs here to
# keep the demo within 15 minutes; experiments/sweeps/science.yaml trains every row alike.
name: quickstart
base: ../narrate2nav.yaml
seeds: [0, 1]
variants:
  narrate2nav: {experiment: ../narrate2nav.yaml}
  no_text: {experiment: ../ablations/no_text.yaml}
  fusion_interleaved: {experiment: ../ablations/fusion_interleaved.yaml}
  fusion_grouped: {experiment: ../ablations/fusion_grouped.yaml}
  pos_sinusoidal: {experiment: ../ablations/pos_sinusoidal.yaml}
  no_pretrain: {experiment: ../ablations/no_pretrain.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml, overrides: [train.epochs=3]}
  vint: {experiment: ../baselines/cpu/vint.yaml, overrides: [train.epochs=3]}
  nomad: {experiment: ../baselines/cpu/nomad.yaml, overrides: [train.epochs=3]}
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
logger:
  wandb: {project: n2n-quickstart}
