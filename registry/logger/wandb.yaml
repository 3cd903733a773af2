description: Weights & Biases; offline unless an API key is configured; a stage is a run of job type <stage> in the group <run name>, the sweep a tag.
params:
  mode: auto (online only with an API key), offline, online or disabled
  project: wandb project
  entity: 'wandb team or user; null: the account''s default'
  group: 'wandb group; null: the experiment run''s name'
  tags: extra tags on every run
