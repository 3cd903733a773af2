# Fixed sinusoidal positional encodings instead of the learned table.
extends: ../narrate2nav.yaml
name: pos_sinusoidal
model:
  positional: {name: sinusoidal}
