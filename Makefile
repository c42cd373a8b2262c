# Fresh-machine entry points: `make serve` (start the service; `make up` / `make down` in the
# background) and `make test` (run the tests).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000
export SSP_DATA ?= $(abspath ../shared/datasets/ethucy)

.PHONY: install test lint serve up down bench bench-stages loadtest loadtest-quick latency clean \
	monitor prometheus-tools

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -c constraints.txt -e '.[test,loadtest]'
	touch $@

# Headless Chromium for the browser tests (tests/app/test_demo.py, tools/demo_screenshots.py):
# the OS package, installed when $(SSP_CHROMIUM) is missing, as root or through sudo.
export SSP_CHROMIUM ?= /usr/bin/chromium
.PHONY: browser-deps
browser-deps:
	@test -x "$(SSP_CHROMIUM)" || { \
	  SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	  $$SUDO apt-get install -y -qq chromium >/dev/null && test -x "$(SSP_CHROMIUM)"; }
test: browser-deps

lint: install
	$(BIN)/ruff check .

# prometheus + promtool, the OS package (tests/test_deploy.py, tests/test_monitoring.py,
# `make monitor`, `make loadtest`): installed when missing, as root or through sudo.
prometheus-tools:
	@command -v promtool >/dev/null 2>&1 && command -v prometheus >/dev/null 2>&1 || { \
	  SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	  $$SUDO apt-get install -y -qq --no-install-recommends prometheus >/dev/null; }

# The container image (Dockerfile; docs/operations.md, "The image"). `make image` builds it with
# docker when a daemon answers, else with podman; without a registry for base images the base is
# made from Debian's packages first (scripts/image_base.sh, cached). `make image-test` runs it as
# the Kubernetes Deployment does and compares its answers with the checkout's (tools/image/check.py).
# image-deps: podman, runc and debootstrap, the OS packages, installed when neither a docker
# daemon nor podman is there, as root or through sudo.
IMAGE ?= ssp-serve:0.1.0
.PHONY: image image-test image-deps
image-deps:
	@docker info >/dev/null 2>&1 || { command -v podman >/dev/null 2>&1 && \
	  command -v runc >/dev/null 2>&1 && command -v debootstrap >/dev/null 2>&1; } || { \
	  SUDO=; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	  $$SUDO apt-get install -y -qq --no-install-recommends podman runc debootstrap >/dev/null; }

image: install image-deps
	$(BIN)/python -m tools.image.build --tag $(IMAGE) $(IMAGE_ARGS)

image-test: image
	$(BIN)/python -m tools.image.check --tag $(IMAGE) $(IMAGE_TEST_ARGS)
test: image-test

# The tests in TEST_WORKERS processes (pytest-xdist), each test file in one of them (its module
# fixtures, e.g. one server for the file, are started once), handed out in the order of
# collection (tests/conftest.py puts the longest files first); TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
test: install prometheus-tools
	$(BIN)/ruff check .
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# python -m app: uvicorn with the SSP_* server settings (header and shutdown timeouts);
# SSP_WORKERS=N: N worker processes, metrics added up across them (app/__main__.py).
serve: install
	HOST=$(HOST) PORT=$(PORT) $(BIN)/python -m app

# One-terminal quick start: the server in the background (log .ssp-serve.log), back once
# /readyz answers (the default model is warmed up); `make down` stops it.
up: install
	$(BIN)/python scripts/serve_bg.py up --host $(HOST) --port $(PORT)

down:
	$(BIN)/python scripts/serve_bg.py down

# Prometheus (deploy/prometheus/: rules, alerts) scraping `make serve` on HOST:PORT, on
# 127.0.0.1:$(PROM_PORT); Ctrl-C stops it. MONITOR_ARGS e.g. --duration 600 --data .prometheus
PROM_PORT ?= 9090
monitor: install prometheus-tools
	$(BIN)/python tools/prom_local.py --target $(HOST):$(PORT) --listen 127.0.0.1:$(PROM_PORT) $(MONITOR_ARGS)

bench: install
	$(BIN)/python bench/bench_core.py

bench-stages: install
	$(BIN)/python bench/bench_stages.py --slstm

# Load test (loadtest/README.md): starts the service on a free loopback port, runs locust for
# ssp-all and slstm-all, then loadtest/added_latency.py (as `make latency`), writes loadtest/results/<UTC date_time>/ and docs/performance.md's
# block (with --prometheus: the server-side quantiles Prometheus computes beside
# locust's; saturation also as 2 workers of one torch thread); <= 15 min. LOADTEST_ARGS
# for more options (e.g. --models ssp-all).
loadtest: install prometheus-tools
	$(BIN)/python loadtest/sweep.py --prometheus --sat-workers 2 --update-docs docs/performance.md \
	  $(LOADTEST_ARGS)
	$(BIN)/python loadtest/mixed_run.py $(MIXED_ARGS)

# Mixed traffic alone (loadtest/mixed_run.py): 8 users for 60 s, 1-4 scenes of 1-1024 agents
# per request, a quarter binary /v2, three models; p50/p95/p99 by agent band, errors, answers
# compared with alone, into docs/performance.md; ~2 min. MIXED_ARGS e.g. --users 6 --duration-s 30
.PHONY: loadtest-mixed soak
loadtest-mixed: install
	$(BIN)/python loadtest/mixed_run.py $(MIXED_ARGS)

# The same mixed traffic for 10 minutes with the server's resident memory sampled (not in CI):
# 0 errors, growth at most 10 % after the warm-up; into docs/operations.md; ~12 min.
soak: install
	$(BIN)/python loadtest/mixed_run.py --duration-s 600 --warmup-s 60 --soak $(MIXED_ARGS)

loadtest-quick: install
	$(BIN)/python loadtest/sweep.py --quick $(LOADTEST_ARGS)

# Added latency alone (loadtest/added_latency.py): JSON /predict, binary /v2 and Social-LSTM at
# 1..1024 agents, interleaved, our own client; ~2 min. LATENCY_ARGS e.g. --calls 3.
latency: install
	$(BIN)/python loadtest/added_latency.py $(LATENCY_ARGS)

# Mutation testing (docs/testing.md; not part of `test` or CI): mutmut over the core modules,
# bounded to MUTATION_BUDGET_MIN minutes, report in build/mutation/report.md.
# MUTATION_ARGS for more options (e.g. --modules ssp/core/geometry.py --jobs 1).
MUTATION_BUDGET_MIN ?= 28
.PHONY: mutation
mutation: $(VENV)/.mutation-installed
	$(BIN)/python tools/mutation.py --budget-min $(MUTATION_BUDGET_MIN) $(MUTATION_ARGS)

$(VENV)/.mutation-installed: $(VENV)/.installed
	$(BIN)/pip install -q -c constraints.txt -e '.[test,loadtest,mutation]'
	touch $@

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache build/mutation
