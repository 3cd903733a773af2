description: open_clip text tower (the visual tower is dropped); encodes each narration as one token.
params:
  model: open_clip architecture name
  pretrained: 'null: random init; a local state_dict file; or an open_clip tag'
  frozen: 'true: the weights are not trained'
  long_text: 'sentences: mean of per-sentence embeddings (nothing lost to the 77-token context); truncate: cut at 77 tokens, warning once with the count'
