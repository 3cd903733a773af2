# The main job (make demo): the paper's whole comparison at CPU size: Narrate2Nav, its text
# ablation (does the language help?) and the field's GNM, ViNT, NoMaD and CityWalker, 2 seeds, on
# CPU, within 15 minutes on 2 cores (with the closed loop and the report). Every stage of
# every variant trains under one budget (docs/runner.md, "Budgets and convergence"): it stops on
# its validation plateau, at most 1280 optimiser steps (NoMaD needs them: at 640 it still improved);
# a row that reached the cap still improving is marked not converged. The from-scratch Student
# and the Teacher-side ablations (fusion, positional encoding, waypoint dropout) are in
# experiments/sweeps/science.yaml.
name: quickstart
base: ../narrate2nav.yaml
seeds: [0, 1]
overrides: [data.episodes_per_scenario=12]   # 60 episodes: at 8, NoMaD's test ADE stayed above half of standing still's
budget: {steps: 1280, patience: 4}   # the same cap and patience for every stage of every variant
variants:
  # the longest runs first, so that the two slots finish together
  nomad: {experiment: ../baselines/cpu/nomad.yaml}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml}
  gnm: {experiment: ../baselines/cpu/gnm.yaml}
  vint: {experiment: ../baselines/cpu/vint.yaml}
  narrate2nav: {experiment: ../narrate2nav.yaml}
  no_text: {experiment: ../ablations/no_text.yaml}
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
logger:
  wandb: {project: n2n-quickstart}
