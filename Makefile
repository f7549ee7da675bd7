# The README's two commands (mini, test) and lint; each installs what it needs on a fresh machine.
PYTHON ?= python
# The CPU build of torch lies on the local disk; a bare `pip install torch` would pull a CUDA build.
TORCH_SPEC ?= torch==2.13.0
# Two OpenMP threads that sleep when idle: with OpenMP's default spin-wait a step shares the cores badly with
# any other process (a 0.76 s GKD step took 11.9 s beside two busy processes; BENCHMARKS.md, "Threads").
OMP_ENV ?= OMP_NUM_THREADS=2 OMP_WAIT_POLICY=PASSIVE

.PHONY: install test lint mini smoke bench gpu-check gpu-wheels

install:
	$(PYTHON) -m pip install -q $(TORCH_SPEC)
	$(PYTHON) -m pip install -q -e '.[test,plot]'

test: install
	$(OMP_ENV) $(PYTHON) -m pytest -q tests

lint:
	$(PYTHON) -m pip install -q ruff==0.17.7
	$(PYTHON) -m ruff check .

mini: install
	$(OMP_ENV) $(PYTHON) -m distill.experiment --recipe mini --out runs/mini --workers 2

smoke: install
	$(OMP_ENV) $(PYTHON) -m distill.experiment --recipe smoke --out runs/smoke

# The GPU acceptance check (bench/gpu_check.py, ~6 min on one H100 / H200; on a CPU it runs its stand-ins). It runs
# offline from the tree on the node's own torch and installs nothing from an index: what the node lacks comes from
# the wheels of `make gpu-wheels` (run where there is network; PY=3.11 for a node with another Python).
gpu-check:
	$(PYTHON) bench/gpu_check.py --out runs/gpu_check

gpu-wheels:
	PY=$(or $(PY),3.12) bench/gpu_wheels.sh gpu_wheels
