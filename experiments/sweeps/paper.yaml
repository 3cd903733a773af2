# Paper size, for GPUs: one run per visible GPU with the local launcher, or a SLURM array
# with `--launcher submitit` (partition, time and GPUs per job below).
name: paper
base: ../paper/narrate2nav.yaml
seeds: [0, 1, 2]
# The local launcher gives each run one GPU; with submitit, set trainer.devices to gpus_per_node.
overrides: [trainer.devices=1, trainer.strategy=auto]
variants:
  narrate2nav: []
  no_text: [model.text=null]
  fusion_interleaved: [model.fusion.name=interleaved]
  fusion_grouped: [model.fusion.name=grouped]
  pos_sinusoidal: [model.positional.name=sinusoidal]
  no_pretrain: ["stages=[finetune,eval]"]
  waypoint_dropout: [teacher.waypoint_dropout=0.5]
  gnm: {experiment: ../baselines/gnm.yaml}
  vint: {experiment: ../baselines/vint.yaml}
  nomad: {experiment: ../baselines/nomad.yaml}
  citywalker: {experiment: ../baselines/citywalker.yaml}
launcher:
  name: local
  # name: submitit
  # partition: gpu
  # timeout_min: 2880
  # gpus_per_node: 8
  # tasks_per_node: 8
logger:
  wandb: {project: n2n-paper}
