"""Where a bridge's memory goes under malformed input: its resident set against its Python heap.

A bridge of ``--count`` C172s runs in a child process that traces its Python allocations
(``tracemalloc``). This process sends it ``--rounds`` rounds of ``--per-round`` malformed inputs
over a real Zenoh router (queries on every verb, batch and per instance, and ``ctrl`` puts:
random bytes, NaN / 1e308 / 400-digit literals, nesting thousands deep, unknown fields, and one
input in ``--big-every`` a ``--big-mb`` MB blob), then asks the child for its RSS (VmRSS) and
its traced Python heap. Printed: a row per round, and the growth of each from the end of the
first round to the end of the last. Heap flat while RSS grows is memory outside Python's
objects: Zenoh's buffers or the C allocator keeping freed blocks.

    python bench/malformed_memory.py [--rounds 4] [--per-round 11000] [--big-mb 10]
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from bridge.protocol import QUERY_VERBS, Keys, ResetRequest, encode
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS

KEYS = Keys("c172", "memory")


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def host(router: str, count: int, pipe) -> None:
    """The child: a bridge, and a sample of its memory on every request from the parent."""
    tracemalloc.start()
    session = open_session(connect=[router])
    bridge = Bridge(session, SIMS["c172"], "hold", count, KEYS.bridge, "skybridge")
    bridge.start()
    bridge.handle(KEYS.verb("reset"), encode(ResetRequest(seeds=list(range(count)))))
    pipe.send("ready")
    while pipe.recv() == "sample":
        current, peak = tracemalloc.get_traced_memory()
        pipe.send((rss_mib(), current / 2**20, peak / 2**20, bridge.diagnostics().rejected_queries))
    bridge.close()
    session.close()


def malformed(rng: np.random.Generator, big: bool, big_mb: float) -> bytes:
    """One malformed payload."""
    if big:
        return rng.bytes(int(big_mb * 2**20))
    depth = int(rng.integers(500, 5000))
    return [
        lambda: rng.bytes(int(rng.integers(0, 512))),
        lambda: b'{"actions": [[' + b"1e308," * 3 + b"NaN]]}",
        lambda: b'{"seeds": [1' + b"0" * 400 + b"]}",
        lambda: b'{"options": ' + b'{"a":' * depth + b"1" + b"}" * (depth + 1),
        lambda: b'{"actions": ' + b"[" * depth + b"]" * depth + b"}",
        lambda: b'{"paused": true, "nonsense": ' + b"1" * 64 + b"}",
    ][int(rng.integers(0, 6))]()


def attack(session, count: int, inputs: int, rng: np.random.Generator, args) -> None:
    keys = [KEYS.verb(v) for v in QUERY_VERBS] + [KEYS.instance_verb(0, v) for v in QUERY_VERBS]
    pending = []
    for k in range(inputs):
        payload = malformed(rng, k % args.big_every == args.big_every - 1, args.big_mb)
        if k % 10 == 9:
            session.put(KEYS.instance_verb(int(rng.integers(0, count)), "ctrl"), payload)
            continue
        pending.append(session.get(keys[int(rng.integers(0, len(keys)))], payload=payload))
        if len(pending) >= 200:
            list(pending.pop(0))
    for replies in pending:
        list(replies)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--per-round", type=int, default=11_000)
    parser.add_argument("--count", type=int, default=2, help="C172s on the bridge")
    parser.add_argument("--big-mb", type=float, default=10.0, help="size of the big blobs")
    parser.add_argument("--big-every", type=int, default=500, help="one big blob in N inputs")
    parser.add_argument("--router", default="tcp/127.0.0.1:17519")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    router = open_session("router", connect=[], listen=[args.router])
    parent, child = multiprocessing.Pipe()
    process = multiprocessing.get_context("spawn").Process(
        target=host, args=(args.router, args.count, child)
    )
    process.start()
    rows = []
    try:
        assert parent.recv() == "ready"
        session = open_session(connect=[args.router])
        time.sleep(0.5)
        rng = np.random.default_rng(args.seed)
        parent.send("sample")
        rows.append(("start", *parent.recv()))
        for r in range(args.rounds):
            started = time.monotonic()
            attack(session, args.count, args.per_round, rng, args)
            parent.send("sample")
            rows.append((f"round {r + 1} ({time.monotonic() - started:.0f} s)", *parent.recv()))
        session.close()
    finally:
        parent.send("stop")
        process.join(30)
        router.close()
    print(f"{args.rounds} x {args.per_round} malformed inputs, 1 in {args.big_every} a "
          f"{args.big_mb:g} MB blob, on a bridge of {args.count} C172s")  # fmt: skip
    print(f"{'':<18} {'RSS MiB':>9} {'Python heap MiB':>16} {'heap peak MiB':>14} {'refused':>9}")
    for label, rss, heap, peak, refused in rows:
        print(f"{label:<18} {rss:>9.1f} {heap:>16.2f} {peak:>14.1f} {refused:>9}")
    first, last = rows[1], rows[-1]
    print(
        f"after round 1 to the end: RSS {last[1] - first[1]:+.1f} MiB "
        f"({100 * (last[1] / first[1] - 1):+.1f} %), Python heap {last[2] - first[2]:+.2f} MiB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
