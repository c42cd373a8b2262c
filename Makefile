# Fresh-machine entry points: `make serve` (start the service; `make up` / `make down` in the
# background) and `make test` (run the tests).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000
export SSP_DATA ?= $(abspath ../shared/datasets/ethucy)

.PHONY: install test lint serve up down bench bench-stages loadtest loadtest-quick clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -c constraints.txt -e '.[test,loadtest]'
	touch $@

lint: install
	$(BIN)/ruff check .

test: install
	$(BIN)/ruff check .
	$(BIN)/pytest -q

# python -m app: uvicorn with the SSP_* server settings (header and shutdown timeouts).
serve: install
	HOST=$(HOST) PORT=$(PORT) $(BIN)/python -m app

# One-terminal quick start: the server in the background (log .ssp-serve.log), back once
# /readyz answers (the default model is warmed up); `make down` stops it.
up: install
	$(BIN)/python scripts/serve_bg.py up --host $(HOST) --port $(PORT)

down:
	$(BIN)/python scripts/serve_bg.py down

bench: install
	$(BIN)/python bench/bench_core.py

bench-stages: install
	$(BIN)/python bench/bench_stages.py --slstm

# Load test (loadtest/README.md): starts the service on a free loopback port, runs locust for
# ssp-all and slstm-all, writes loadtest/results/<UTC date_time>/ and docs/performance.md's
# block; <= 15 min. LOADTEST_ARGS for more options (e.g. --models ssp-all).
loadtest: install
	$(BIN)/python loadtest/sweep.py --update-docs docs/performance.md $(LOADTEST_ARGS)

loadtest-quick: install
	$(BIN)/python loadtest/sweep.py --quick $(LOADTEST_ARGS)

# Mutation testing (docs/testing.md; not part of `test` or CI): mutmut over the core modules,
# bounded to MUTATION_BUDGET_MIN minutes, report in build/mutation/report.md.
# MUTATION_ARGS for more options (e.g. --modules ssp/geometry.py --jobs 1).
MUTATION_BUDGET_MIN ?= 28
.PHONY: mutation
mutation: $(VENV)/.mutation-installed
	$(BIN)/python tools/mutation.py --budget-min $(MUTATION_BUDGET_MIN) $(MUTATION_ARGS)

$(VENV)/.mutation-installed: $(VENV)/.installed
	$(BIN)/pip install -q -c constraints.txt -e '.[test,loadtest,mutation]'
	touch $@

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache build/mutation
