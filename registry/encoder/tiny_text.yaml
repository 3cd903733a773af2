description: CPU-sized hashed bag of words and bigrams text encoder, no tokenizer files or weights.
params:
  buckets: 4096
  out_dim: 64
  pretrained: null
  frozen: false
