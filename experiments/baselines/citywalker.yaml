# CityWalker at its released size (config/citywalk_2000hr.yaml): a frozen DINOv2 ViT-B/14 at 350x630,
# 16 transformer layers of 8 heads; the network's defaults. Its published encoder weights are asked
# for: offline, set model.pretrained to a local timm state_dict of vit_base_patch14_dinov2 (with no
# hub and no file the run stops within seconds naming the key; null trains on a random frozen encoder). GPU.
extends: published.yaml
name: paper-citywalker
policy: {name: citywalker}
model:
  pretrained: timm/vit_base_patch14_dinov2.lvd142m
