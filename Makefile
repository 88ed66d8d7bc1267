# DexKnot: the two commands are `make repro` and `make test`. Both install what
# is missing first (system packages, .venv, the project) and skip what is done.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
INSTALLED := $(VENV)/.dexknot-installed

export PATH := $(CURDIR)/$(BIN):$(PATH)
export MUJOCO_GL ?= egl
export MLFLOW_DISABLE_TELEMETRY ?= true
export DVC_NO_ANALYTICS ?= 1

.PHONY: install repro test test-fast bench doctor clean-outputs

install: $(INSTALLED)

$(INSTALLED): pyproject.toml scripts/install_system_packages.sh
	bash scripts/install_system_packages.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	# openpi's client (runtime tests) pins numpy<2 but works with numpy 2: install it without its pins.
	$(BIN)/python -m pip install --quiet --no-deps 'openpi-client==0.1.2'
	touch $@

repro: install
	$(BIN)/dvc repro

test: install
	$(BIN)/python -m pytest

test-fast: install
	$(BIN)/python -m pytest -m "not slow"

bench: install
	$(BIN)/python bench/run_all.py

doctor: install
	$(BIN)/dexknot doctor
