# cps_bench — `make help` lists the targets.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
PYTHON  := $(BIN)/python
export PYTHONHASHSEED := 0

.DEFAULT_GOAL := help
.PHONY: help venv system-deps test test-ci test-slow test-all lint format docs docs-serve bench bench-rl smoke sweep ui clean mutate mutate-sample

help: ## list the targets (coloured on a terminal only)
	@if [ -t 1 ]; then c='\033[36m'; e='\033[0m'; else c=''; e=''; fi; \
	grep -E '^[a-zA-Z_.-]+:.*?## ' $(MAKEFILE_LIST) | awk -v c="$$c" -v e="$$e" 'BEGIN{FS=":.*?## "}{printf "  %s%-12s%s %s\n", c, $$1, e, $$2}'

venv: $(VENV) ## create .venv: CPU torch first, then the project (editable) with dev extras

$(VENV): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,bench]'
	@touch $(VENV)

system-deps: ## apt-get the Debian packages of the SLURM and browser tests (root; else those tests skip)
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge chromium

TEST_JOBS ?= auto

test: $(VENV) ## run the fast test suite (no sweeps, no servers), one worker per core (TEST_JOBS=1: serial)
	$(BIN)/pytest -q -m "not slow" -n $(TEST_JOBS) --dist loadfile

test-ci: $(VENV) ## the slow tests CI runs beside make test: a smoke sweep of seed sets, a crashed job and its resume
	$(BIN)/pytest -q -m "slow and ci"

test-slow: $(VENV) ## run the slow tests only (sweeps, MLflow server, SLURM cluster, browser)
	$(BIN)/pytest -q -m slow

test-all: test test-slow ## run every test: the fast suite on one worker per core, then the slow one in one process

lint: $(VENV) ## ruff check and format check
	$(BIN)/ruff check cps_bench tests experiments benchmarks hydra_plugins
	$(BIN)/ruff format --check cps_bench tests experiments benchmarks hydra_plugins

format: $(VENV) ## apply ruff fixes and formatting
	$(BIN)/ruff check --fix cps_bench tests experiments benchmarks hydra_plugins
	$(BIN)/ruff format cps_bench tests experiments benchmarks hydra_plugins

DOCS_PORT ?= 8000
docs: $(VENV) ## build the documentation site into site/ (mkdocs, warnings are errors)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

docs-serve: $(VENV) ## serve the documentation site at http://127.0.0.1:$(DOCS_PORT), rebuilt on every change
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve --strict --dev-addr 127.0.0.1:$(DOCS_PORT)

NPROC := $(shell nproc 2>/dev/null || echo 2)

PLANT_ARG := $(if $(PLANT),plant=$(PLANT))

sweep: $(VENV) ## the paper study (experiment=paper; PLANT=<name> for another plant), parallel, then the report
	$(PYTHON) -m cps_bench.run -m experiment=paper hydra/launcher=joblib hydra.launcher.n_jobs=$(NPROC) $(PLANT_ARG)

smoke: $(VENV) ## the paper grid at the smoke budget (minutes; PLANT=<name> for another plant)
	$(PYTHON) -m cps_bench.run -m experiment=smoke hydra/launcher=joblib hydra.launcher.n_jobs=$(NPROC) $(PLANT_ARG)

bench: $(VENV) ## the env and MPC benchmarks (JSON under benchmarks/results/; docs/benchmarks.md)
	$(PYTHON) benchmarks/bench_env.py --out benchmarks/results/bench_env.json
	$(PYTHON) benchmarks/bench_mpc.py --out benchmarks/results/bench_mpc.json

bench-rl: $(VENV) ## PPO and DDPG against stable-baselines3 on the numpy env (~15 min)
	$(PYTHON) benchmarks/bench_ppo.py --repeats 3 --out benchmarks/results/bench_ppo.json
	$(PYTHON) benchmarks/bench_ddpg.py --repeats 3 --out benchmarks/results/bench_ddpg.json

MUTATE_JOBS ?= 1
MUTANTS ?=
mutate: $(VENV) ## mutation testing of the core with mutmut (hours; not in CI); MUTANTS='cps_bench.evaluation.kpi.*' limits it
	$(BIN)/pip install -q 'mutmut>=3.8,<4'
	$(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(MUTANTS)
	$(PYTHON) experiments/mutation_scores.py --out experiments/results/mutation.json

MUTATE_SAMPLE ?= 20
mutate-sample: $(VENV) ## mutation testing of a stratified sample (MUTATE_SAMPLE mutants per module, ~1 h; not in CI)
	$(BIN)/pip install -q 'mutmut>=3.8,<4'
	mkdir -p experiments/results
	$(PYTHON) experiments/mutation_sample.py generate
	$(PYTHON) experiments/mutation_sample.py sample --per-module $(MUTATE_SAMPLE) > experiments/results/mutation_sample.txt
	$(BIN)/mutmut run --max-children $(MUTATE_JOBS) $$(cat experiments/results/mutation_sample.txt)
	$(PYTHON) experiments/mutation_sample.py score experiments/results/mutation_sample.txt

UI_PORT ?= 5000
ui: $(VENV) ## the MLflow UI for mlruns/ (URI=<tracking uri>: another store; EXPERIMENT=paper: the study), at the latest sweep's runs
	$(PYTHON) -m cps_bench.runner.ui --port $(UI_PORT) $(if $(URI),--uri $(URI)) $(if $(EXPERIMENT),--experiment $(EXPERIMENT))

clean: ## remove caches and Hydra outputs (keeps mlruns/)
	rm -rf outputs multirun site .pytest_cache .ruff_cache
