description: CPU-sized hashed bag of words and bigrams text encoder, no tokenizer files or weights.
params:
  buckets: 4096
  out_dim: 64
  pretrained: null
  frozen: false
  long_text: sentences  # sentences: mean of per-sentence bags; truncate: the whole text as one bag (no context limit, nothing is cut)
