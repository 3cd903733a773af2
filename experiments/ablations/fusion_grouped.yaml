# Grouped tokens a1..an, o1..on instead of early fusion.
extends: ../narrate2nav.yaml
name: fusion_grouped
model:
  fusion: {name: grouped}
