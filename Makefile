# Everything runs from a local virtual environment that the first target creates.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Foxglove's own WebSocket client (npm), which the tests connect to `skybridge foxglove` with.
NODE_CLIENT := $(VENV)/node
NODE_STAMP := $(NODE_CLIENT)/.installed

.PHONY: demo test lint format bench mavproxy-mission policy swarm-policies drone-policies clean

# The Quickstart: the whole stack (`skybridge up`) for the four-minute mission at 4x real
# time, about a minute of wall clock; then everything stops in order.
# The stack flies the mission, then the shipped policy and the PID baseline fly the scenarios.
demo: $(STAMP)
	$(BIN)/skybridge up --duration 240 --speed 4
	$(BIN)/skybridge agent eval --policy agent/policies/c172.pt --episodes 5

test: $(STAMP) $(NODE_STAMP) lint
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
	$(BIN)/python bench/drone.py
	$(BIN)/python bench/scaleout.py
	$(BIN)/python bench/soak.py

# MAVProxy itself uploads a mission and flies it in AUTO (pyproject's mavproxy extra: it pulls
# OpenCV, about 1 GB, so only this target installs it).
mavproxy-mission: $(STAMP)
	$(BIN)/pip install -e '.[mavproxy]'
	$(BIN)/python bench/mavproxy_mission.py

# The shipped policy: PPO, seed 0, a residual on the PID baseline's set-points, on three target
# steps in four-minute episodes from the seed task's start (deterministic on one machine: the
# same command writes the same file there).
POLICY_RUN ?= runs/policy-c172
POLICY_OUT ?= agent/policies/c172.pt
POLICY_STEPS ?= 600000
POLICY_SEED ?= 0
policy: $(STAMP)
	$(BIN)/skybridge agent train --sim c172-residual --algo ppo --seed $(POLICY_SEED) --quiet \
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

# The shipped drone policies, one per algorithm, seed 0, on the random platform and spawn, each
# for its budget in agent.agent_sims.DRONE_STEPS unless DRONE_STEPS is set (deterministic: the same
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

$(NODE_STAMP): $(STAMP)
	npm install --silent --no-audit --no-fund --prefix $(NODE_CLIENT) \
		@foxglove/ws-protocol@0.8.0 ws@8.18.3
	touch $(NODE_STAMP)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis *.egg-info
