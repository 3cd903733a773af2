# Paper size (GPU): DINOv2 ViT-L/14 + CLIP ViT-B/32 text Teacher, ResNet50 Student, 6x256x8 transformer.
# The published weights are asked for: offline, set each pretrained key to a local weights file
# (a timm/open_clip state_dict); with no hub and no file the run stops within seconds naming the key.
name: paper-narrate2nav
data:
  name: synthetic
  image_size: [224, 224]
  context: 5
model:
  d_model: 256
  vision: {name: dinov2, variant: large, image_size: 224, pretrained: timm/vit_large_patch14_dinov2.lvd142m, frozen: true}
  text: {name: clip, model: ViT-B-32, pretrained: openai, frozen: true}
  student_vision: {name: resnet50, image_size: 224, pretrained: a1_in1k}
  transformer: {layers: 6, heads: 8, ff_mult: 4, dropout: 0.1}
  projector: [1024, 1024, 1024]
# the stages train at the paper's epochs, batch and lr: Narrate2Nav's defaults (n2n/policies/narrate2nav.py)
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: bf16-mixed
