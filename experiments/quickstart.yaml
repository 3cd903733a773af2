# Narrate2Nav at CPU size: the paper's architecture at its `tiny` size (Narrate2Nav.tiny: tiny
# encoders, a 2-layer transformer) on small images. Trains on the embedded synthetic dataset in
# minutes on 2 cores.
extends: cpu.yaml
name: quickstart
teacher: {epochs: 8, batch_size: 64, lr: 1.0e-3}
pretrain: {epochs: 6, batch_size: 64, lr: 1.0e-3}
finetune: {epochs: 8, batch_size: 64, lr: 1.0e-3}
