# Every target creates and fills .venv itself when it is missing, so a fresh clone needs only `make`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.echo-vla-installed
# torch is pinned and installed first: any other version or an open range can pull a multi-GB CUDA build.
TORCH  := torch==2.13.0
EXTRAS := text,sim,serve,viz,dev
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: setup test demo lint bench bench-setup test-lerobot clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e '.[$(EXTRAS)]'
	@touch $@

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/echo-vla demo $(DEMO_ARGS)

lint: $(STAMP)
	$(BIN)/python -m ruff check src tests benchmarks

bench-setup: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[$(EXTRAS),bench]'

bench: bench-setup
	$(BIN)/python benchmarks/run_all.py $(BENCH_ARGS)

# LeRobot pi0 / pi0.5 / SmolVLA integration tests in their own Python 3.12 venv (.venv-lerobot); see docs/lerobot.md.
test-lerobot:
	bash scripts/test_lerobot.sh $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build dist src/*.egg-info .pytest_cache
