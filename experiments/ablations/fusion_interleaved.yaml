# Interleaved tokens a1, o1, a2, o2, ... instead of early fusion.
extends: ../narrate2nav.yaml
name: fusion_interleaved
model:
  fusion: {name: interleaved}
