# make demo   create .venv if missing, install, run the main job (heuristic allocators,
#             N = 30, lambda = 0.6, 500 episodes; table on stdout, record in results/)
# make test   create .venv if missing, install with test extras, ruff check, pytest
# make lint   ruff check only
#
# Stamp files in .venv record what was installed; they are redone when pyproject.toml
# changes. torch is pinned (==2.13.0) in pyproject.toml.

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install
TEST_STAMP := $(VENV)/.stamp-install-test

# Empty = every registered allocator (stagrl evaluate's default); e.g. DEMO_POLICIES="greedy".
DEMO_POLICIES ?=
DEMO_ARGS ?= --agents 30 --rate 0.6 --episodes 500 --json results/demo.json

.PHONY: demo test lint

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e .
	touch $@

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e '.[test]'
	touch $@ $(STAMP)

demo: $(STAMP)
	mkdir -p results
	$(BIN)/stagrl evaluate $(foreach p,$(DEMO_POLICIES),--policy $(p)) $(DEMO_ARGS)

test: $(TEST_STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/pytest -q

lint: $(TEST_STAMP)
	$(BIN)/ruff check src tests
