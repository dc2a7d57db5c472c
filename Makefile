# utility_jax: the README's commands call these targets.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install run test test-all bench lint gridworld

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/pip install -q -e ".[dev]"

run: install
	$(BIN)/python -m utility_jax.run --task ant

# Tests share one persistent XLA compilation cache (fresh per `make test`, removed afterwards):
# many tests compile the same tiny programs (the CLI's stages, resumed runs), and a compile
# served from the cache is bit-identical to a fresh one.
TEST_ENV := JAX_PLATFORMS=cpu JAX_DISABLE_MOST_OPTIMIZATIONS=1 \
	JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.2 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0

# `make test` (CI) runs every test not marked slow; `make test-all` adds the slow ones (the MJX
# tasks' wrapper checks, the TD3 and PPO mirrors of the SAC baseline tests, the forced-device
# sharding checks, end-to-end CLI runs), each with a fresh cache, on 2 workers.
RUN_TESTS := cache=$$(mktemp -d) && trap 'rm -rf "$$cache"' EXIT && \
	$(TEST_ENV) JAX_COMPILATION_CACHE_DIR="$$cache" \
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

test: install
	$(RUN_TESTS) -m "not slow"

test-all: install
	$(RUN_TESTS)

bench: install
	$(BIN)/python benchmarks/sac_throughput.py

gridworld: install
	$(BIN)/python -m utility_jax.tabular.gridworld --out runs/gridworld

lint: install
	$(BIN)/ruff check utility_jax tests benchmarks experiments
