# The paper's text ablation: remove only the Teacher's text encoder.
extends: ../narrate2nav.yaml
name: no_text
model:
  text: null
