description: DINOv2 ViT/14 (timm vit_<variant>_patch14_dinov2), CLS token per frame; frozen by default.
params:
  variant: small (22M), base (86M), large (304M) or giant (1.1B)
  image_size: input size the ViT is built for
  pretrained: 'null: random init; a local file path; or a hub tag (only when a hub is reachable)'
  frozen: 'true: the weights are not trained'
