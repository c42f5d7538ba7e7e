# The README's two commands. Each does all of the set-up (idempotently) first.
#   make bench   run the main job: a small default benchmark
#   make test    run the whole test suite
VENV ?= .venv
BIN := $(VENV)/bin
export MS_SKIP_ASSET_DOWNLOAD_PROMPT := 1
PYTEST_ARGS ?=

.PHONY: bench test setup lint

setup:
	@bash scripts/setup.sh

BENCH_OUT ?= runs/quick

bench: setup
	$(BIN)/cvm-bench doctor
	$(BIN)/cvm-bench run quick --out $(BENCH_OUT)
	$(BIN)/cvm-bench leaderboard $(BENCH_OUT)
	$(BIN)/cvm-bench report $(BENCH_OUT)

test: setup
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff check cvm_bench tests benchmarks
