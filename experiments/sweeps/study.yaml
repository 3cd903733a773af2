# The study behind docs/results.md: the demo's six policies (experiments/sweeps/quickstart.yaml,
# its data, budget and launcher) with a third seed. Run after `make demo` into the same store,
# it reuses the demo's two seeds' stages and trains only seed 2:
#   n2n sweep experiments/sweeps/study.yaml --out runs/demo
#   n2n sim runs/demo --episodes 10 --expert --parallel 2 --threads 1
#   n2n compare runs/demo --reference narrate2nav --out runs/demo/study
extends: quickstart.yaml
name: study
seeds: [0, 1, 2]
