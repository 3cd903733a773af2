description: ResNet50 (timm), 2048-d pooled features per frame; the paper's Student encoder.
params:
  image_size: resize frames to this size; null keeps the data's image size
  pretrained: 'null: random init; a local file path; or a hub tag'
  frozen: 'true: the weights are not trained'
