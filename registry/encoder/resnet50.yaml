description: ResNet50 (timm), 2048-d pooled features per frame; the paper's Student encoder.
params:
  image_size: null      # null keeps the data's image size
  pretrained: null
  frozen: false
