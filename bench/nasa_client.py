"""NASA's own X-Plane Connect client (nasa/XPlaneConnect's ``Python3/src/xpc``) against
``skybridge xpc``, for the benches. The client is not a Skybridge dependency: it is loaded
from a checkout's folder, fetched, never committed."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path


def load_nasa_client(folder: Path):
    """NASA's ``xpc`` module from ``folder`` (its package directory inside)."""
    init = folder / "xpc" / "__init__.py"
    if not init.is_file():
        sys.exit(f"no NASA XPC client at {init}: give --nasa-client the Python3/src folder")
    spec = importlib.util.spec_from_file_location("xpc", init)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def start_adapter(router: str, bridge: str, port: int) -> subprocess.Popen:
    """``skybridge xpc`` for ``bridge`` on UDP ``port`` (its first episodes seeded 0)."""
    command = [sys.executable, "-m", "skybridge", "xpc", "--bridge", bridge, "--port", str(port)]
    command += ["--seed", "0", "--connect", router]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def connect(xpc, port: int, timeout_s: float = 60.0):
    """A NASA client on ``port`` once the adapter answers."""
    deadline = time.monotonic() + timeout_s
    while True:
        client = xpc.XPlaneConnect(xpHost="127.0.0.1", xpPort=port, timeout=200)
        try:
            client.getPOSI()
            return client
        except Exception:  # NASA's client raises a bare Exception on a timeout
            client.close()
            if time.monotonic() > deadline:
                sys.exit(f"no XPC adapter answered on udp 127.0.0.1:{port}")
            time.sleep(0.5)
