# Narrate2Nav with DAgger after fine-tuning: the Student drives the simulator, the expert labels the
# states it visits, the Student trains on the aggregate (docs/dagger.md). The Teacher and the
# Student's pretraining are the quickstart's, reused by hash; only the Student learns from the new
# states (docs/dagger.md, "The Teacher").
extends: [../narrate2nav.yaml, ../dagger/rounds.yaml]
name: dagger
stages: [teacher, pretrain, finetune, dagger, eval]
