# cps_bench — `make help` lists the targets.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
PYTHON  := $(BIN)/python
export PYTHONHASHSEED := 0

.DEFAULT_GOAL := help
.PHONY: help test test-slow lint format bench smoke sweep ui clean

help: ## list the targets
	@grep -E '^[a-zA-Z_.-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN{FS=":.*?## "}{printf "  \033[36m%-10s\033[0m %s\n", $$1, $$2}'

$(VENV): pyproject.toml ## create the virtualenv (CPU torch first, then the project with dev extras)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	@touch $(VENV)

test: $(VENV) ## run the fast test suite
	$(BIN)/pytest -q -m "not slow"

test-slow: $(VENV) ## run the slow tests too
	$(BIN)/pytest -q

lint: $(VENV) ## ruff check and format check
	$(BIN)/ruff check cps_bench tests experiments
	$(BIN)/ruff format --check cps_bench tests experiments

format: $(VENV) ## apply ruff fixes and formatting
	$(BIN)/ruff check --fix cps_bench tests experiments
	$(BIN)/ruff format cps_bench tests experiments

bench: $(VENV) ## run the benchmarks (results under experiments/results/)
	mkdir -p experiments/results
	$(PYTHON) experiments/bench_env.py --out experiments/results/bench_env.json

clean: ## remove caches and Hydra outputs (keeps mlruns/)
	rm -rf outputs multirun .pytest_cache .ruff_cache
