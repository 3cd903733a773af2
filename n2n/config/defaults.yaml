# Every experiment starts from these values; plugin slots are filled from their registry cards.
name: experiment
description: ""
seed: 0
stages: [teacher, pretrain, finetune, eval]
data:
  name: synthetic
model:
  d_model: 256
  vision: {name: dinov2}          # the Teacher's encoder of future frames (frozen)
  text: {name: clip}              # the Teacher's narration encoder; null is the text ablation
  student_vision: {name: resnet50}
  fusion: {name: early}
  positional: {name: learned}
  transformer: {layers: 6, heads: 8, ff_mult: 4, dropout: 0.1}
  decoder: {name: mlp}
  goal_mask_prob: 0.5
  projector: [1024, 1024, 1024]  # Barlow Twins projector widths (Linear-BN-ReLU x2, Linear)
loss: {name: mse}                # the waypoint loss of the teacher and finetune stages
teacher: {epochs: 267, batch_size: 64, lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_epochs: 0,
          limit_batches: null, val_every: 1, feature_cache: true}
pretrain: {epochs: 300, batch_size: 64, lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_epochs: 0,
           limit_batches: null, val_every: 1, loss: {name: barlow_twins}}
finetune: {epochs: 447, batch_size: 64, lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_epochs: 0,
           limit_batches: null, val_every: 1, freeze_encoder: false}
eval:
  split: test
  batch_size: 64
  metrics: [ade, fde, aoe, collision]
trainer:
  accelerator: auto
  devices: 1
  strategy: auto
  num_nodes: 1
  precision: 32-true
  gradient_clip_val: null
logger:
  csv: {}
  wandb: null
  tensorboard: null
