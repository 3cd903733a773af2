description: open_clip text tower (the visual tower is dropped); encodes each narration as one token.
params:
  model: open_clip architecture name
  pretrained: 'null: random init; a local state_dict file; or an open_clip tag'
  frozen: 'true: the weights are not trained'
