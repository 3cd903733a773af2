# The full Narrate2Nav pipeline: Teacher -> Student pretraining (Barlow Twins) -> fine-tuning -> eval.
# CPU-sized so it runs anywhere; experiments/paper/narrate2nav.yaml is the paper-sized version.
extends: quickstart.yaml
name: narrate2nav
description: Teacher with future frames, waypoints and narrations; RGB-only Student distilled from it.
