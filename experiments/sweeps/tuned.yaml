# The same tuning budget for every policy (docs/runner.md, "Tuning"): each row's learning rate is
# searched with 8 Optuna trials (TPE, median pruning, on the final stage's validation ADE), then
# its 2 seeds run with the best values (seed 0 is the best trial itself, reused). Every trial and
# every run trains under the demo's matched budget (at most 1280 steps a stage, early stopping,
# patience 4), so no row is decided by how long it trained. NoMaD's step budget is that cap, the
# same for every variant, not a tuned value: tuning it per variant would undo the matched budget.
# Narrate2Nav tunes its Student's fine-tuning lr: every trial shares one Teacher and one
# pretraining. CPU-sized like experiments/sweeps/quickstart.yaml. On 2 cores shared with other
# jobs its 40 trials took 64 min of the two slots (NoMaD's half of it) and the 10 seed runs 14 min
# more; the outcome is in docs/results.md, "Tuned comparison". With 8 trials TPE is still in its
# 10 seeded start-up trials: every policy is tried at the same 8 learning rates.
#   n2n sweep experiments/sweeps/tuned.yaml --out runs/tuned
#   n2n compare runs/tuned --out runs/tuned/report        # runs/tuned/tuning.md: budget and choices
extends: matched.yaml   # the demo's data and matched budget, for every trial and run
name: tuned
seeds: [0, 1]
tune: {trials: 8, metric: val/ade, direction: minimize, sampler: tpe, pruner: median, seed: 0}
variants:
  narrate2nav:
    experiment: ../narrate2nav.yaml
    tune: {space: {finetune.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}}}
  gnm:
    experiment: ../baselines/cpu/gnm.yaml
    tune: {space: &lr {train.lr: {type: float, low: 1.0e-4, high: 1.0e-2, log: true}}}
  vint: {experiment: ../baselines/cpu/vint.yaml, tune: {space: *lr}}
  nomad: {experiment: ../baselines/cpu/nomad.yaml, tune: {space: *lr}}
  citywalker: {experiment: ../baselines/cpu/citywalker.yaml, tune: {space: *lr}}
# matched.yaml's launcher: two trials (then two runs) at a time share the 2 cores
