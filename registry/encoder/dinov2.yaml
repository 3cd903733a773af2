description: DINOv2 ViT/14 (timm vit_<variant>_patch14_dinov2), CLS token per frame; frozen by default.
params:
  variant: small        # small (22M) | base (86M) | large (304M) | giant (1.1B)
  image_size: 224
  pretrained: null      # null = random init; a local file path; or a hub tag (only when a hub is reachable)
  frozen: true
