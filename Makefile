# The README's two commands. Each does all of the set-up (idempotently) first.
#   make bench   run the main job: a small default benchmark
#   make test    run the test suite (all but the `slow` tests), on PYTEST_WORKERS processes
#   make test-slow  run the `slow` tests alone (minutes each; CI runs them after `make test`)
VENV ?= .venv
BIN := $(VENV)/bin
export MS_SKIP_ASSET_DOWNLOAD_PROMPT := 1
PYTEST_ARGS ?=
# pytest-xdist workers (one per core of a 2-core machine); a test file is one unit of work (tests/conftest.py
# groups them, the offline files together), so module fixtures and datasets are built once. 0: no workers.
PYTEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(PYTEST_WORKERS)),-p no:xdist,-n $(PYTEST_WORKERS) --dist loadgroup)

.PHONY: bench test test-slow setup lint

setup:
	@bash scripts/setup.sh

BENCH_OUT ?= runs/quick

bench: setup
	$(BIN)/cvm-bench doctor
	$(BIN)/cvm-bench run quick --out $(BENCH_OUT)
	$(BIN)/cvm-bench leaderboard $(BENCH_OUT)
	$(BIN)/cvm-bench report $(BENCH_OUT)

test: setup
	$(BIN)/python -m pytest $(XDIST) $(PYTEST_ARGS)

test-slow: setup
	$(BIN)/python -m pytest -m slow -p no:xdist $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff check cvm_bench tests benchmarks
