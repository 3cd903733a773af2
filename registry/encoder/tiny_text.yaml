description: CPU-sized hashed bag of words and bigrams text encoder, no tokenizer files or weights.
params:
  buckets: hash buckets of the bag of words and bigrams
  out_dim: feature width per narration
  pretrained: 'null: random init; a local state_dict file'
  frozen: 'true: the weights are not trained'
  long_text: 'sentences: mean of per-sentence bags; truncate: the whole text as one bag (no context limit, nothing is cut)'
