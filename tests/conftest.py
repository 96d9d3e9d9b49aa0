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


@pytest.fixture(scope="module")
def router_endpoint():
    """A real embedded router (a Python session in router mode) on a loopback port."""
    from tests.bus import free_endpoint, start_router

    endpoint = free_endpoint()
    session = start_router(endpoint)
    yield endpoint
    session.close()
