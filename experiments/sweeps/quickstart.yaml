# The main job (make demo): Narrate2Nav, its ablations and the from-scratch Student, 2 seeds, on CPU.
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
launcher: {name: local}
logger:
  wandb: {project: n2n-quickstart}
