import pytest

from sim.c172 import C172Env


@pytest.fixture
def make_env():
    """Build C172 envs and close them after the test."""
    envs: list[C172Env] = []

    def make(task="hold", **overrides) -> C172Env:
        env = C172Env(task, **overrides)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()
