# torchrl_frmd — one-command set-up, demo and tests on a fresh machine.
#
#   make demo    set up (if needed) and run the main job on its small embedded default
#   make test    set up (if needed), lint (ruff) and run the test suite (the exact command CI runs)
#   make lint    ruff only
#
# Set-up is idempotent: a stamp file records that .venv matches pyproject.toml.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.frmd-installed
TORCH_VERSION ?= 2.13.0
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa
export RL_WARNINGS ?= 0

.PHONY: setup system demo lint test bench clean-venv

setup: $(STAMP) system

# torch first, pinned: a bare `torch` (or a range admitting a newer release) would pull a multi-GB CUDA
# build here; 2.13.0 lies on disk for this machine kind (see the shared ENVIRONMENT notes).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "torch==$(TORCH_VERSION)"
	$(PY) -m pip install -q -e ".[all]"
	touch $(STAMP)

system:
	bash scripts/setup_system.sh

demo: setup
	$(PY) examples/distill_metaworld.py

lint: setup
	$(PY) -m ruff check .

test: lint
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_prodmp.py

clean-venv:
	rm -rf $(VENV)
