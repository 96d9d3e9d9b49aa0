"""The swarm hosted by ``skybridge bridge --sim swarm:exp9``: multi-agent steps over a real
router, the same bits as the local env, the shipped policy flying it, clear errors."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from agent import load_policy
from bridge.bus import BridgeRejected, Bus
from bridge.client import RemoteEnv, RemoteParallelEnv
from bridge.protocol import AgentsStepReply, AgentsStepRequest, ResetReply, ResetRequest
from sim import swarm
from skybridge.cli import main
from tests.bus import start_bridge_process, stop

AGENTS = ("agent_1", "agent_2", "agent_3")
POLICY = Path(__file__).parents[1] / "agent" / "policies" / "swarm-exp9.pt"


@pytest.fixture
def swarm_bridge(router_endpoint):
    process = start_bridge_process(router_endpoint, "flock", 2, "--sim", "swarm:exp9")
    yield router_endpoint
    stop(process)


def test_a_bridged_swarm_passes_the_api_test_and_matches_the_local_env(swarm_bridge):
    with contextlib.ExitStack() as stack:
        remote = RemoteParallelEnv("swarm", instance=1, connect=[swarm_bridge], discover_timeout=30)
        stack.callback(remote.close)
        assert remote.possible_agents == ["agent_1", "agent_2", "agent_3"]
        assert remote.observation_space("agent_2").shape == (7,)
        parallel_api_test(remote, num_cycles=30)
        local = swarm.parallel_env("exp9")
        policy = load_policy(POLICY)
        totals = []
        for env in (remote, local):
            observations, _ = env.reset(seed=5)
            total = 0.0
            while env.agents:
                actions = policy.act(observations, deterministic=True)
                observations, rewards, terminated, truncated, _ = env.step(actions)
                total += sum(rewards.values())
            totals.append(total)
            last = observations
        assert totals[0] == pytest.approx(totals[1], rel=1e-6)
        assert totals[0] > 150  # the shipped policy flies the bridged swarm as it flies locally
        assert truncated == dict.fromkeys(remote.possible_agents, True)
        assert not any(terminated.values())
        np.testing.assert_array_equal(sorted(last), remote.possible_agents)
        with pytest.raises(RuntimeError, match=r"call reset\(\)"):  # the episode is over
            remote.step(dict.fromkeys(remote.possible_agents, np.zeros(5)))


def test_one_step_agents_query_steps_every_instance_and_bad_steps_are_refused(swarm_bridge):
    with contextlib.ExitStack() as stack:
        bus = Bus("swarm", connect=[swarm_bridge])
        stack.callback(bus.close)
        info = bus.discover(None, 30)[0]
        assert (info.sim, info.variant, info.count) == ("swarm", "exp9", 2)
        keys = bus.keys(info.bridge)
        reset = bus.query_all(
            [(info.bridge, keys.verb("reset"), ResetRequest(seeds=[1, 2]))], ResetReply
        )[0]
        local = swarm.SwarmWorlds(swarm.make_config("exp9"), 2)
        local_obs = local.reset([1, 2])
        np.testing.assert_allclose(reset.observations[1]["agent_3"], local_obs[2][1], rtol=1e-6)
        action = [0.0, 0.0, 1.0, 0.0, 0.0]  # left
        request = AgentsStepRequest(actions=[{agent: action for agent in AGENTS}] * 2)
        reply = bus.query_all([(info.bridge, keys.verb("step_agents"), request)], AgentsStepReply)[
            0
        ]
        _, rewards, _ = local.step(swarm.action_to_force(np.array([[action] * 3] * 2)))
        assert len(reply.rewards) == 2
        assert reply.rewards[0]["agent_2"] == pytest.approx(rewards[0, 1])
        assert reply.rewards[1]["agent_1"] == pytest.approx(rewards[1, 0])
        bad = AgentsStepRequest(actions=[{"agent_1": action, "agent_7": action}])
        with pytest.raises(BridgeRejected, match="takes actions of"):
            bus.query_all(
                [(info.bridge, keys.instance_verb(0, "step_agents"), bad)], AgentsStepReply
            )
        short = AgentsStepRequest(actions=[{agent: [1.0] for agent in AGENTS}])
        with pytest.raises(BridgeRejected, match="bad_shape"):
            bus.query_all(
                [(info.bridge, keys.instance_verb(0, "step_agents"), short)], AgentsStepReply
            )
        # the bad queries moved nothing: the next good step matches the local world's
        step_all = [(info.bridge, keys.verb("step_agents"), request)]
        reply = bus.query_all(step_all, AgentsStepReply)[0]
        _, rewards, _ = local.step(swarm.action_to_force(np.array([[action] * 3] * 2)))
        assert reply.rewards[0]["agent_3"] == pytest.approx(rewards[0, 2])
        # a single-agent step is refused
        env = RemoteEnv("swarm", connect=[swarm_bridge], discover_timeout=30)
        stack.callback(env.close)
        with pytest.raises(BridgeRejected, match="use step_agents"):
            env.step(np.zeros(5))
        with pytest.raises(ValueError, match="use RemoteParallelEnv"):
            env.reset(seed=0)


def test_a_real_time_swarm_bridge_is_refused_clearly(router_endpoint, capsys):
    args = ["bridge", "--sim", "swarm:exp9", "--realtime", "1", "--connect", router_endpoint]
    assert main(args) == 2
    assert "multi-agent sim: lockstep only" in capsys.readouterr().err
