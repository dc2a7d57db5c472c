# utility_jax: the README's commands call these targets.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install run test test-fast bench lint gridworld

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/pip install -q -e ".[dev]"

run: install
	$(BIN)/python -m utility_jax.run --task ant

test: install
	JAX_PLATFORMS=cpu JAX_DISABLE_MOST_OPTIMIZATIONS=1 $(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

test-fast: install
	JAX_PLATFORMS=cpu JAX_DISABLE_MOST_OPTIMIZATIONS=1 $(BIN)/python -m pytest -q -m "not slow"

bench: install
	$(BIN)/python benchmarks/sac_throughput.py

gridworld: install
	$(BIN)/python -m utility_jax.tabular.gridworld --out runs/gridworld

lint: install
	$(BIN)/ruff check utility_jax tests benchmarks experiments
