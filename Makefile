# Everything is set up from a bare clone: a .venv with torch==2.13.0 first (the CPU build
# on this disk; an open range would make pip fetch a CUDA build), then the project with the
# versions tested here (constraints.txt).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
THREADS ?= 1
# Test workers (pytest-xdist): both cores of a 2-core machine, a file per worker at a time, so the
# README's blocks (tests/test_readme.py) run in order on one.
WORKERS ?= 2
# imitation and seals, the peers the tabular IRL tests compare with (tests/irl/_imitation_peer.py),
# installed apart: imitation 1.0.1 needs gymnasium 0.29 and stable-baselines3 2.2, the project
# gymnasium 1.4. Their pure-Python packages go, without dependencies, into a folder that only those
# tests put on a subprocess's path (numpy, torch, scipy and matplotlib come from $(VENV)). The pins
# live here, not in constraints.txt, whose gymnasium==1.4.0 they would contradict.
PEER := $(VENV)/imitation-test
PEER_STAMP := $(PEER)/.installed
PEER_PACKAGES := imitation==1.0.1 seals==0.2.1 stable-baselines3==2.2.1 gymnasium==0.29.1 pandas==2.3.3 \
	python-dateutil==2.9.0.post0 six==1.17.0 pytz==2026.6 tzdata==2026.6
# MushroomRL 1.10.2, the peer of the REPS speed benchmark (benchmarks/reps_speed.py), apart in the same
# way (it pins numpy 1.24 and torch 2.5.1): its REPS takes numpy and scipy from $(VENV), and its package
# imports cv2 and pygame on the way, so those two come along. Only that benchmark puts it on its path.
MUSHROOM := $(VENV)/mushroom-test
MUSHROOM_STAMP := $(MUSHROOM)/.installed
MUSHROOM_PACKAGES := mushroom-rl==1.10.2 opencv-python-headless==4.11.0.86 pygame==2.6.1

.PHONY: install test lint format demo benchmarks clean

install: $(STAMP) $(PEER_STAMP) $(MUSHROOM_STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

$(PEER_STAMP): Makefile | $(STAMP)
	rm -rf $(PEER)
	$(PY) -m pip install --quiet --no-deps --target $(PEER) $(PEER_PACKAGES)
	touch $(PEER_STAMP)

$(MUSHROOM_STAMP): Makefile | $(STAMP)
	rm -rf $(MUSHROOM)
	$(PY) -m pip install --quiet --no-deps --target $(MUSHROOM) $(MUSHROOM_PACKAGES)
	touch $(MUSHROOM_STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: lint $(PEER_STAMP)
	OMP_NUM_THREADS=$(THREADS) MKL_NUM_THREADS=$(THREADS) MUJOCO_GL=egl $(PY) -m pytest -n $(WORKERS) --dist loadfile --durations=25

demo: $(STAMP)
	OMP_NUM_THREADS=2 MUJOCO_GL=egl $(PY) -m trainers.active_reward seed=0 run_dir=runs/demo/$$(date +%Y%m%d-%H%M%S)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
