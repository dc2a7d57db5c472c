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

# The tests are compile-bound (tiny configs): XLA's optimisation passes mostly off compile them
# about 1.5x faster (tests/test_sac.py + test_td3.py: 305 s -> 204 s on 2 cores); results agree
# up to float rounding, which no test depends on.
test: install
	JAX_PLATFORMS=cpu JAX_DISABLE_MOST_OPTIMIZATIONS=1 $(BIN)/python -m pytest -q -x -n 2 --dist loadfile --durations=15

test-fast: install
	JAX_PLATFORMS=cpu JAX_DISABLE_MOST_OPTIMIZATIONS=1 $(BIN)/python -m pytest -q -m "not slow"

bench: install
	$(BIN)/python benchmarks/sac_throughput.py

gridworld: install
	$(BIN)/python -m utility_jax.tabular.gridworld --out runs/gridworld

lint: install
	$(BIN)/ruff check utility_jax tests benchmarks experiments
