# The main job (make demo): the paper's whole comparison at CPU size: Narrate2Nav, its text
# ablation (does the language help?) and the field's GNM, ViNT, NoMaD and CityWalker, 2 seeds, on
# CPU, within 15 minutes on 2 cores (with the closed loop and the report), on the demo's data and
# under its matched budget (matched.yaml: at most 1280 steps a stage, patience 4). The
# from-scratch Student and the Teacher-side ablations (fusion, positional encoding, waypoint
# dropout) are in experiments/sweeps/science.yaml.
extends: matched.yaml
name: quickstart
seeds: [0, 1]
variants:
  # the longest runs first, so that the two slots finish together
  nomad: {experiment: ../baselines/cpu/nomad.yaml}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml}
  vint: {experiment: ../baselines/cpu/vint.yaml}
  narrate2nav: {experiment: ../narrate2nav.yaml}
  no_text: {experiment: ../ablations/no_text.yaml}
logger:
  wandb: {project: n2n-quickstart}
