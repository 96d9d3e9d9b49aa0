"""Hosts on one machine: each a Linux network namespace with its own address, joined to the
machine's own namespace by a veth pair, so that bridges on them reach the router over a real
network interface, as bridges on other machines do.

Making namespaces needs root (CAP_NET_ADMIN) and iproute2's ``ip``. Without them,
:func:`simulated_hosts` falls back to processes on loopback and says why in ``reason``.

:func:`start_bridge` starts a bridge process on this machine, for every bench.

Host ``k`` (1-based) of a run gets the subnet ``10.<octet>.<k>.0/24``: its end of the veth is
``.2``, the machine's end ``.1``, where the router listens for it. A host reaches only the
router's address on its own link; the machine's namespace (the trainer) reaches every host.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field


def bridge_command(router: str, name: str, count: int, *extra: str) -> list[str]:
    """``skybridge bridge`` hosting ``count`` instances as ``name``, joined to ``router``
    (``extra``: more options, e.g. ``--sim``)."""
    command = [sys.executable, "-m", "skybridge", "bridge", "--name", name, "--count", str(count)]
    return [*command, "--connect", router, *extra]


def start_bridge(
    router: str, name: str, count: int, *extra: str, stderr: int | None = subprocess.DEVNULL
) -> subprocess.Popen:
    """:func:`bridge_command` as a process on this machine, its output discarded (``stderr``
    None: shown)."""
    return subprocess.Popen(
        bridge_command(router, name, count, *extra), stdout=subprocess.DEVNULL, stderr=stderr
    )


@dataclass(frozen=True)
class Host:
    """Where one bridge runs: its namespace (None on loopback) and the addresses of its link."""

    namespace: str | None
    address: str
    router_address: str

    @property
    def command_prefix(self) -> list[str]:
        """What runs a command on this host."""
        return [] if self.namespace is None else ["ip", "netns", "exec", self.namespace]

    def bridge_command(self, router_port: int, name: str, count: int, *extra: str) -> list[str]:
        """``skybridge bridge`` on this host: it listens on its own address and joins the
        router through its link."""
        router, listen = f"tcp/{self.router_address}:{router_port}", f"tcp/{self.address}:0"
        command = bridge_command(router, name, count, "--listen", listen, *extra)
        return [*self.command_prefix, *command]


@dataclass
class Hosts:
    """The hosts of a run; ``isolated`` says whether they are namespaces, ``reason`` why not."""

    hosts: list[Host]
    isolated: bool
    reason: str = ""
    _links: list[str] = field(default_factory=list, repr=False)

    def router_endpoints(self, port: int) -> list[str]:
        """Where the router listens: loopback for this machine's processes, and one address
        on each host's link."""
        addresses = dict.fromkeys(["127.0.0.1", *(h.router_address for h in self.hosts)])
        return [f"tcp/{address}:{port}" for address in addresses]

    @property
    def description(self) -> str:
        if self.isolated:
            names = ", ".join(f"{h.namespace} ({h.address})" for h in self.hosts)
            return f"{len(self.hosts)} network namespaces: {names}"
        return f"{len(self.hosts)} loopback processes (no namespaces: {self.reason})"


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {result.stderr.strip()}")


def _used_subnets() -> set[str]:
    routes = subprocess.run(["ip", "-4", "route"], capture_output=True, text=True, check=True)
    return {line.split()[0] for line in routes.stdout.splitlines() if line}


def _second_octet(count: int) -> int:
    """A ``10.x`` block none of whose ``10.x.k.0/24`` is routed here already (another run, a
    real network)."""
    used = _used_subnets()
    for octet in range(200 + os.getpid() % 50, 256):
        if not any(f"10.{octet}.{k}.0/24" in used for k in range(1, count + 1)):
            return octet
    raise OSError("no free 10.x.0.0/16 block for the namespaces")


def _unavailable() -> str:
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return ""


@contextlib.contextmanager
def simulated_hosts(count: int, loopback: bool = False) -> Iterator[Hosts]:
    """``count`` hosts, as network namespaces if this machine allows it (and ``loopback`` is
    False), else as loopback; removed again when the context ends."""
    reason = "loopback asked for" if loopback else _unavailable()
    tag = f"sb{os.getpid() % 100000}"
    created = Hosts([], isolated=not reason, reason=reason)
    try:
        if created.isolated:
            octet = _second_octet(count)
            for k in range(1, count + 1):
                namespace, outside, inside = f"{tag}-h{k}", f"{tag}h{k}", f"{tag}n{k}"
                subnet = f"10.{octet}.{k}"
                _ip("netns", "add", namespace)
                created.hosts.append(Host(namespace, f"{subnet}.2", f"{subnet}.1"))
                _ip("link", "add", outside, "type", "veth", "peer", "name", inside)
                created._links.append(outside)
                _ip("link", "set", inside, "netns", namespace)
                _ip("addr", "add", f"{subnet}.1/24", "dev", outside)
                _ip("link", "set", outside, "up")
                _ip("-n", namespace, "addr", "add", f"{subnet}.2/24", "dev", inside)
                _ip("-n", namespace, "link", "set", inside, "up")
                _ip("-n", namespace, "link", "set", "lo", "up")
                _ip("netns", "exec", namespace, "true")  # processes can run inside it
    except OSError as exc:
        _remove(created)
        created = Hosts([], isolated=False, reason=str(exc))
    if not created.isolated:
        created.hosts = [Host(None, "127.0.0.1", "127.0.0.1") for _ in range(count)]
    try:
        yield created
    finally:
        _remove(created)


def _remove(hosts: Hosts) -> None:
    """Delete the links and namespaces (each namespace's end of a veth goes with its pair)."""
    for link in hosts._links:
        subprocess.run(["ip", "link", "del", link], capture_output=True, check=False)
    for host in hosts.hosts:
        if host.namespace is not None:
            subprocess.run(["ip", "netns", "del", host.namespace], capture_output=True, check=False)
