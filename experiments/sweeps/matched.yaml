# The demo's data and matched budget, stated once: the sweeps that compare policies at CPU size
# (quickstart.yaml, science.yaml, tuned.yaml) extend this file and add their variants and seeds.
# Every stage of every variant trains under one budget (docs/runner.md, "Budgets and
# convergence"): it stops on its validation plateau (patience 4), at most 1280 optimiser steps
# (NoMaD needs them: at 640 it still improved), and its artifact is the best validation's; a row
# that reached the cap still improving is marked not converged. On its own it runs Narrate2Nav.
name: matched
base: ../narrate2nav.yaml
seeds: [0, 1]
overrides: [data.episodes_per_scenario=12]   # 60 episodes: at 8, NoMaD's test ADE stayed above half of standing still's
budget: {steps: 1280, patience: 4}   # the same cap and patience for every stage of every variant
launcher: {name: local, parallel: 2}   # two runs at a time share the 2 cores
