description: Weights & Biases; offline unless an API key is configured; the sweep sets group and tags.
params:
  mode: auto (online only with an API key), offline, online or disabled
  project: wandb project
  entity: 'wandb team or user; null: the account''s default'
  group: 'wandb group; null: the sweep''s name'
  tags: extra tags on every run
