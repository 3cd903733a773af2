description: ResNet18 (timm), 512-d pooled features per frame.
params:
  image_size: resize frames to this size; null keeps the data's image size
  pretrained: 'null: random init; a local file path; or a hub tag'
  frozen: 'true: the weights are not trained'
