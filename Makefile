# make demo         create .venv if missing, install from the lock, rank the products (the
#                   paper's baselines, the strongest heuristics, the clairvoyant ceiling, the
#                   shipped learners; N = 30, lambda = 0.6, 100 episodes with 95% CIs, the
#                   clairvoyant planner on the first 5; table on stdout, record in results/).
#                   The full comparison (every non-experimental allocator, 500 episodes,
#                   the OR-Tools planners on the first 10): .venv/bin/stagrl evaluate
#                   --offline-episodes 10
# make test         create .venv if missing, install the test lock, ruff check, pytest
# make lint         ruff check only
# make lock         re-resolve pyproject.toml's ranges into requirements/lock*.txt (pip-tools)
# make test-latest  fresh .venv-latest with the newest versions pyproject.toml allows, then
#                   ruff and pytest: shows dependency drift before it reaches the lock
#
# What gets installed is decided by the committed lock files, not by the day's registry;
# stamp files in .venv record what was installed and are redone when a lock changes.

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install
TEST_STAMP := $(VENV)/.stamp-install-test
LOCK := requirements/lock.txt
TEST_LOCK := requirements/lock-test.txt
PIP_TOOLS := pip-tools==7.7.0
COMPILE := $(BIN)/pip-compile -q --strip-extras --no-emit-index-url --no-emit-find-links

# The products: the paper's baselines (greedy, hungarian, mappo, maddpg, stagrl), the strongest
# heuristics (centralised match-cover, hungarian-dl and hungarian-eta; decentralised
# auction-cover and least-cost-reach), the ceiling (clairvoyant: it knows the future) and the
# shipped learners (stagrl-complete, stagrl-generalist). Empty = every non-experimental
# allocator (stagrl evaluate's default).
DEMO_POLICIES ?= greedy hungarian mappo maddpg stagrl hungarian-dl hungarian-eta \
	match-cover least-cost-reach auction-cover clairvoyant stagrl-complete stagrl-generalist
# 100 episodes (the CIs say what that buys); the OR-Tools planner takes seconds per episode;
# the leaderboard gives each allocator's paired difference from the best heuristic
DEMO_ARGS ?= --agents 30 --rate 0.6 --episodes 100 --offline-episodes 5 \
	--paired match-cover --json results/demo.json

.PHONY: demo test lint lock test-latest

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(LOCK) pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -r $(LOCK)
	$(BIN)/python -m pip install --no-deps -e .
	touch $@

$(TEST_STAMP): $(TEST_LOCK) pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -r $(TEST_LOCK)
	$(BIN)/python -m pip install --no-deps -e .
	touch $@ $(STAMP)

demo: $(STAMP)
	mkdir -p results
	$(BIN)/stagrl evaluate $(foreach p,$(DEMO_POLICIES),--policy $(p)) $(DEMO_ARGS)

test: $(TEST_STAMP)
	$(BIN)/ruff check src tests scripts
	$(BIN)/pytest -q

lint: $(TEST_STAMP)
	$(BIN)/ruff check src tests scripts

lock: | $(BIN)/python
	$(BIN)/python -m pip install $(PIP_TOOLS)
	$(COMPILE) -o $(LOCK) pyproject.toml
	$(COMPILE) --extra test -o $(TEST_LOCK) pyproject.toml

test-latest:
	rm -rf .venv-latest
	$(PYTHON) -m venv .venv-latest
	.venv-latest/bin/python -m pip install --upgrade -e '.[test]'
	.venv-latest/bin/python -m pip list
	.venv-latest/bin/ruff check src tests scripts
	.venv-latest/bin/pytest -q
