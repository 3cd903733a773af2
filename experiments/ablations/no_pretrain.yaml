# The Student trained from scratch: no Teacher, no Barlow Twins pretraining.
extends: ../narrate2nav.yaml
name: no_pretrain
stages: [finetune, eval]
