# The same tuning budget for every policy (docs/runner.md, "Tuning"): each row's learning rate (and
# NoMaD's step budget, its epochs) is searched with 8 Optuna trials (TPE, median pruning, on the
# final stage's validation ADE), then its 2 seeds run with the best values (seed 0 is the best
# trial itself, reused). Narrate2Nav tunes its Student's fine-tuning lr: every trial shares one
# Teacher and one pretraining. CPU-sized like experiments/sweeps/quickstart.yaml; estimated at
# 40-60 minutes on 2 cores (not measured).
#   n2n sweep experiments/sweeps/tuned.yaml --out runs/tuned
#   n2n compare runs/tuned --out runs/tuned/report        # runs/tuned/tuning.md: budget and choices
name: tuned
base: ../narrate2nav.yaml
seeds: [0, 1]
tune: {trials: 8, metric: val/ade, direction: minimize, sampler: tpe, pruner: median, seed: 0}
variants:
  narrate2nav:
    experiment: ../narrate2nav.yaml
    overrides: [teacher.epochs=4, pretrain.epochs=4, finetune.epochs=5]
    tune: {space: {finetune.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}}}
  gnm:
    experiment: ../baselines/cpu/gnm.yaml
    overrides: &base [train.epochs=3]
    tune: {space: &lr {train.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}}}
  vint: {experiment: ../baselines/cpu/vint.yaml, overrides: *base, tune: {space: *lr}}
  nomad:
    experiment: ../baselines/cpu/nomad.yaml
    overrides: *base
    tune:
      space:
        train.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}
        train.epochs: {type: int, low: 3, high: 8}      # its step budget: the denoiser learns slowly
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml, overrides: *base, tune: {space: *lr}}
launcher: {name: local, parallel: 2}   # two trials (then two runs) at a time share the 2 cores
