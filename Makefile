# Everything is set up from a bare clone: a .venv with torch==2.13.0 first (the CPU build
# on this disk; an open range would make pip fetch a CUDA build), then the project with the
# versions tested here (constraints.txt).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
THREADS ?= 1

.PHONY: install test lint format demo benchmarks clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: lint
	OMP_NUM_THREADS=$(THREADS) MKL_NUM_THREADS=$(THREADS) MUJOCO_GL=egl $(PY) -m pytest

demo: $(STAMP)
	OMP_NUM_THREADS=2 MUJOCO_GL=egl $(PY) -m trainers.active_reward seed=0 run_dir=runs/demo/$$(date +%Y%m%d-%H%M%S)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
