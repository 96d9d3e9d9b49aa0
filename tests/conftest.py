import pytest

from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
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


@pytest.fixture
def hosted(router_endpoint):
    """Start in-process bridges (each on its own peer session) and stop them afterwards."""
    started = []

    def host(
        name: str, count: int, speed: float | None = None, variant: str = "hold", **task
    ) -> Bridge:
        spec = SIMS["c172"].with_task("task", **task) if task else SIMS["c172"]
        session = open_session(connect=[router_endpoint])
        bridge = Bridge(session, spec, variant, count, name, "skybridge", speed=speed)
        bridge.start()
        started.append((bridge, session))
        return bridge

    yield host
    for bridge, session in started:
        bridge.close()
        session.close()
