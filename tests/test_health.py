"""``skybridge health`` against real liveliness tokens, and the tokens the services declare."""

from __future__ import annotations

import pytest

from bridge.protocol import Keys, ServiceKeys
from bridge.session import open_session
from skybridge.cli import main
from tests.bus import wait_until


def health(router_endpoint: str, token: str, timeout: str = "1") -> int:
    return main(["health", "--token", token, "--timeout", timeout, "--connect", router_endpoint])


def test_health_passes_while_the_token_lives_and_fails_once_it_is_gone(router_endpoint, capsys):
    key = ServiceKeys("recorder", "probe").token
    session = open_session(connect=[router_endpoint])
    try:
        token = session.liveliness().declare_token(key)
        assert health(router_endpoint, key, timeout="10") == 0
        assert capsys.readouterr().out.split() == [key]
        assert health(router_endpoint, "skybridge/service/*/probe", timeout="10") == 0  # wildcards
        token.undeclare()
        # The undeclaration reaches the router asynchronously: until it has, the token answers.
        assert wait_until(lambda: health(router_endpoint, key) == 1, timeout=15)
        assert "no liveliness token matches" in capsys.readouterr().err
    finally:
        session.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--token", "skybridge//x"], "not a Zenoh key expression"),
        (["--token", "skybridge/x", "--timeout", "0"], "--timeout must be positive"),
        (["--token", "skybridge/x", "--connect", "nonsense"], "nonsense"),
    ],
)
def test_health_rejects_bad_input_with_a_clear_error(args, message, capsys):
    assert main(["health", *args]) == 2
    assert message in capsys.readouterr().err


def test_service_keys_are_one_scheme_beside_bridges_and_agents():
    assert ServiceKeys("xpc", "xpc").token == "skybridge/service/xpc/xpc"
    assert ServiceKeys("mavlink", "gcs-1", "fleet/a").token == "fleet/a/service/mavlink/gcs-1"
    with pytest.raises(ValueError, match="service kind"):
        ServiceKeys("bridge", "x")
    with pytest.raises(ValueError, match="service name"):
        ServiceKeys("xpc", "a/b")
    with pytest.raises(ValueError, match="not a sim"):
        Keys("service")  # a sim named 'service' would share the services' keys
