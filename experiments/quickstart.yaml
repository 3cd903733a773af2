# Narrate2Nav at CPU size: the paper's architecture with tiny encoders and small images.
# Trains on the embedded synthetic dataset in minutes on 2 cores.
extends: cpu.yaml
name: quickstart
model:
  d_model: 64
  vision: {name: tiny_cnn, channels: [16, 32, 32, 64], out_dim: 64, frozen: true}   # frozen random features: cached once
  text: {name: tiny_text, out_dim: 64}
  student_vision: {name: tiny_cnn, channels: [16, 32, 32, 64], out_dim: 64}
  transformer: {layers: 2, heads: 4, ff_mult: 2, dropout: 0.1}
  decoder: {name: mlp, hidden: [128]}
  projector: [256, 256, 256]
teacher: {epochs: 8, batch_size: 64, lr: 1.0e-3}
pretrain: {epochs: 6, batch_size: 64, lr: 1.0e-3}
finetune: {epochs: 8, batch_size: 64, lr: 1.0e-3}
