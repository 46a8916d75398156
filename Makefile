# Every target creates and fills .venv itself when it is missing, so a fresh clone needs only `make`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.echo-vla-installed
# torch is pinned and installed first: any other version or an open range can pull a multi-GB CUDA build.
TORCH  := torch==2.13.0
EXTRAS := text,fast,sim,serve,viz,dev
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: setup sysdeps test test-serve demo lint bench bench-setup bench-serve test-lerobot clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e '.[$(EXTRAS)]'
	@touch $@

# Debian's chromium drives the HTML explorer's browser test; without root or apt that test skips.
sysdeps:
	@command -v chromium >/dev/null 2>&1 || { \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	  || echo "chromium could not be installed: the explorer browser test will skip"; }

# the lint runs first: a broken import contract (pyproject.toml, docs/architecture.md) fails the tests too
test: lint
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/echo-vla demo $(DEMO_ARGS)

lint: $(STAMP)
	$(BIN)/python -m ruff check src tests benchmarks
	$(BIN)/lint-imports

bench-setup: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[$(EXTRAS),bench]'

bench: bench-setup
	$(BIN)/python benchmarks/run_all.py $(BENCH_ARGS)

# The serving tests alone (the first run creates .venv-openpi: openpi-client 0.1.2 pins numpy<2).
test-serve: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_serve.py tests/test_serve_echo.py tests/test_serve_openpi.py tests/test_serve_cli.py

bench-serve: $(STAMP)
	$(BIN)/python benchmarks/serve_load.py --prepare /tmp/serve-bench $(SERVE_BENCH_ARGS)

# LeRobot pi0 / pi0.5 / SmolVLA integration tests in their own Python 3.12 venv (.venv-lerobot); see docs/lerobot.md.
test-lerobot:
	bash scripts/test_lerobot.sh $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) .venv-openpi .venv-lerobot build dist src/*.egg-info .pytest_cache .import_linter_cache .grimp_cache
