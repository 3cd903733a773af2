# The study at paper size, for GPUs (one run per visible GPU with the local launcher, or SLURM
# with --launcher submitit): a larger embedded dataset at 224x224, 3 seeds, every variant and
# baseline. Published weights are asked for (experiments/paper/narrate2nav.yaml); point them at
# local files where no hub is reachable.
name: science-gpu
base: ../paper/narrate2nav.yaml
seeds: [0, 1, 2]
overrides: [data.episodes_per_scenario=40, trainer.devices=1, trainer.strategy=auto]
variants:
  narrate2nav: []
  no_text: [model.text=null]
  no_pretrain: ["stages=[finetune,eval]"]
  fusion_interleaved: [model.fusion.name=interleaved]
  fusion_grouped: [model.fusion.name=grouped]
  pos_sinusoidal: [model.positional.name=sinusoidal]
  waypoint_dropout: [teacher.waypoint_dropout=0.5]
  gnm: {experiment: ../baselines/gnm.yaml}
  vint: {experiment: ../baselines/vint.yaml}
  nomad: {experiment: ../baselines/nomad.yaml}
  citywalker: {experiment: ../baselines/citywalker.yaml}
launcher: {name: local}
logger:
  wandb: {project: n2n-science}
