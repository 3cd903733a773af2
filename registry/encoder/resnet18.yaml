description: ResNet18 (timm), 512-d pooled features per frame.
params:
  image_size: null
  pretrained: null
  frozen: false
