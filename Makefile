# Everything runs from a local virtual environment that the first target creates.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint format bench policy swarm-policies clean

demo: $(STAMP)
	$(BIN)/skybridge demo

test: $(STAMP) lint
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python bench/env_throughput.py
	$(BIN)/python bench/baseline.py
	$(BIN)/python bench/bridge_throughput.py
	$(BIN)/python bench/recorder.py
	$(BIN)/python bench/train_c172.py
	$(BIN)/python bench/swarm.py

# The shipped policy: PPO, seed 0, behind the reference governor, on three target steps in
# four-minute episodes from the seed task's start (deterministic: the same command writes the
# same file).
POLICY_RUN ?= runs/policy-c172
POLICY_OUT ?= agent/policies/c172.pt
POLICY_STEPS ?= 600000
policy: $(STAMP)
	$(BIN)/skybridge agent train --sim c172 --algo ppo --seed 0 --quiet \
		--steps $(POLICY_STEPS) --run-dir $(POLICY_RUN) --export $(POLICY_OUT)

# The shipped swarm policies: MADDPG, seed 0, 1 M env steps of seed 001's exp9 and exp10 each
# (deterministic: the same command writes the same files).
SWARM_RUN ?= runs/policy-swarm
SWARM_OUT ?= agent/policies
SWARM_STEPS ?= 1000000
SWARM_EXPERIMENTS ?= exp9 exp10
swarm-policies: $(STAMP)
	for exp in $(SWARM_EXPERIMENTS); do \
		$(BIN)/skybridge agent train --sim swarm:$$exp --algo maddpg --seed 0 --quiet \
			--steps $(SWARM_STEPS) --run-dir $(SWARM_RUN)-$$exp \
			--export $(SWARM_OUT)/swarm-$$exp.pt || exit 1; \
	done

# The CPU build of PyTorch goes in first, pinned: an unpinned torch would pull a CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
		{ echo "Python >= 3.11 is required (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis *.egg-info
