# Two commands matter: `make demo` (the main job) and `make test`.
VENV   ?= .venv
PYTHON ?= $(shell command -v python3.11 || command -v python3)
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.n2n-installed
export HF_HUB_OFFLINE ?= 1
export WANDB_MODE ?= offline

.PHONY: install test test-slow mutation demo bench clean

install: $(STAMP)

# Re-runs only when pyproject.toml changes; pip is told to reuse what is installed.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,onnx]'
	@touch $(STAMP)

# One pytest-xdist worker a core (each single-threaded, tests/conftest.py); worksteal keeps a
# module's tests together, so its module fixtures are mostly built once. TEST_WORKERS=0: serial.
TEST_WORKERS ?= 2
test: install
	$(PY) -m pytest -q -m "not slow" -p no:cacheprovider -n $(TEST_WORKERS) --dist worksteal --durations=15

test-slow: install
	$(PY) -m pytest -q -m slow -p no:cacheprovider || [ $$? -eq 5 ]  # 5: none collected

# Mutation testing over the core modules (pyproject [tool.mutmut]); CPU heavy, not part of `make test`.
# MUTATE picks modules by mutant-name glob, e.g. make mutation MUTATE='n2n.models.losses*'
MUTATE ?= n2n.models.losses* n2n.models.tokens* n2n.analysis.metrics* n2n.artifacts* n2n.runner.plan* n2n.policies.narrate2nav* n2n.data.tables*
mutation: install
	$(PY) -m pip install -q -e '.[mutation]'
	OMP_NUM_THREADS=1 $(VENV)/bin/mutmut run --max-children 1 $(foreach m,$(MUTATE),'$(m)')
	$(VENV)/bin/mutmut results

demo: install
	$(VENV)/bin/n2n sweep experiments/sweeps/quickstart.yaml --out runs/demo
	$(VENV)/bin/n2n sim runs/demo --episodes 2 --expert --parallel 2 --threads 1
	$(VENV)/bin/n2n compare runs/demo --reference narrate2nav --out runs/demo/report

bench: install
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf runs .n2n-cache .pytest_cache
