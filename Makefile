# Fresh-machine entry points: `make serve` (start the service) and `make test` (run the tests).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000
export SSP_DATA ?= $(abspath ../shared/datasets/ethucy)

.PHONY: install test lint serve bench loadtest clean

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

serve: install
	$(BIN)/uvicorn app.main:app --host $(HOST) --port $(PORT)

bench: install
	$(BIN)/python bench/bench_core.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache
