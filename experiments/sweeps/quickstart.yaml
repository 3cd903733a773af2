# The main job (make demo): Narrate2Nav, its ablations, the from-scratch Student and the field's
# baselines (CPU-sized GNM, ViNT, NoMaD), 2 seeds, on CPU, within 15 minutes on 2 cores: fewer
# epochs than the experiments' own (docs/benchmarks.md has the curves that chose them);
# experiments/sweeps/science.yaml trains every row alike and longer.
name: quickstart
base: ../narrate2nav.yaml
seeds: [0, 1]
variants:
  # the demo's budget: the Narrate2Nav stages stop where their validation curves flatten
  narrate2nav: {experiment: ../narrate2nav.yaml, overrides: &demo [teacher.epochs=4, pretrain.epochs=4, finetune.epochs=5]}
  no_text: {experiment: ../ablations/no_text.yaml, overrides: *demo}
  fusion_interleaved: {experiment: ../ablations/fusion_interleaved.yaml, overrides: *demo}
  fusion_grouped: {experiment: ../ablations/fusion_grouped.yaml, overrides: *demo}
  pos_sinusoidal: {experiment: ../ablations/pos_sinusoidal.yaml, overrides: *demo}
  no_pretrain: {experiment: ../ablations/no_pretrain.yaml, overrides: *demo}
  gnm: {experiment: ../baselines/cpu/gnm.yaml, overrides: [train.epochs=3]}
  vint: {experiment: ../baselines/cpu/vint.yaml, overrides: [train.epochs=3]}
  nomad: {experiment: ../baselines/cpu/nomad.yaml, overrides: [train.epochs=3]}
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
logger:
  wandb: {project: n2n-quickstart}
