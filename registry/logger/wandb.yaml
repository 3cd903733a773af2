description: Weights & Biases; offline unless an API key is configured; the sweep sets group and tags.
params:
  mode: auto
  project: n2n
  entity: null
  group: null
  tags: []
