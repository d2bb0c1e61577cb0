# Two entry points for a fresh clone with only python3: `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-slow lint bench setup clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch and torchvision first, pinned together: pip takes this pair from local disk here.
	$(BIN)/pip install --quiet "torch==2.14.1" "torchvision==0.29.1"
	$(BIN)/pip install --quiet -e ".[dev,navsim,ray]"
	touch $(STAMP)

setup: $(STAMP)

## The main job on the embedded default world.
run: $(STAMP)
	WANDB_MODE=$${WANDB_MODE:-offline} $(BIN)/idol-rl pretrain

## The test suite (slow checks excluded; see test-slow), on TEST_WORKERS pytest-xdist workers
## (tests/conftest.py gives each worker its share of the cores: 1 torch/OpenMP thread of 2).
TEST_WORKERS ?= 2
TEST_DIST ?= worksteal
test: $(STAMP)
	WANDB_MODE=disabled $(BIN)/python -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist $(TEST_DIST)

test-slow: $(STAMP)
	WANDB_MODE=disabled $(BIN)/python -m pytest -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs outputs
