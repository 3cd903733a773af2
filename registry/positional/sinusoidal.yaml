description: Fixed sine/cosine positional encodings.
params:
  max_len: 64
