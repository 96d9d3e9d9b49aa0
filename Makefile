# Everything runs from a local virtual environment that the first target creates.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint format bench policy drone-policies clean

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

# The shipped policy: PPO, seed 0, on the seed task in one-minute episodes (deterministic:
# the same command writes the same file).
POLICY_RUN ?= runs/policy-c172
POLICY_OUT ?= agent/policies/c172.pt
POLICY_STEPS ?= 400000
policy: $(STAMP)
	$(BIN)/skybridge agent train --sim c172:hold-short --algo ppo --seed 0 --quiet \
		--steps $(POLICY_STEPS) --run-dir $(POLICY_RUN) --export $(POLICY_OUT)

# The shipped drone policies, one per algorithm, seed 0, on the random platform and spawn, each
# for its budget in agent.sims.DRONE_STEPS unless DRONE_STEPS is set (deterministic: the same
# command writes the same files). The actor-critic updates every 64 steps: checkpoints every
# 1000 updates, not the default 50, or writing them takes longer than the training.
DRONE_POLICY_DIR ?= agent/policies
DRONE_RUNS ?= runs/policy-drone
DRONE_STEPS ?=
drone-policies: $(STAMP)
	$(foreach algo,reinforce ac gae ppo,$(BIN)/skybridge agent train --sim drone --algo $(algo) \
		--seed 0 --quiet $(if $(DRONE_STEPS),--steps $(DRONE_STEPS)) --checkpoint-every 1000 \
		--run-dir $(DRONE_RUNS)/$(algo) \
		--export $(DRONE_POLICY_DIR)/drone-$(algo).pt &&) true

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
