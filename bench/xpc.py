"""X-Plane Connect through ``skybridge xpc``, timed with NASA's own Python client.

A router in this process, two ``skybridge bridge`` processes of one C172 each (lockstep, and
real time at 1x) and a ``skybridge xpc`` process for each; the client runs in this process.

1. **A gym's step loop.** GYM_XPLANE_ML's ``step`` (adderbyte/GYM_XPLANE_ML,
   ``gym_xplane/envs/xplane_envBase.py``) as NASA's client sends it: ``getCTRL``, resume,
   ``sendCTRL``, its 0.3 ms sleep, pause, ``getDREFs`` of the three local velocities,
   ``getPOSI``, then nine ``getDREF`` calls (16 datagrams, 13 replies), on the lockstep
   bridge, for ``--seconds``. Reported: turns per second, the simulated time per turn (0.1 s
   when every turn is one agent step) and the ratio to X-Plane's real time (10 turns a
   second at the gym's 10 Hz).
2. **Reads.** ``getDREFs`` of 14 datarefs, back to back, on each bridge: requests answered
   per second.

NASA's client is not a Skybridge dependency: ``--nasa-client`` is the folder holding its
``xpc`` package (``Python3/src`` of a nasa/XPlaneConnect checkout).

    python bench/xpc.py --nasa-client PATH [--seconds 5] [--router tcp/127.0.0.1:17519]
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path

from hosts import start_bridge
from nasa_client import connect, load_nasa_client, start_adapter

from bridge.session import open_session

GYM_STATE = [f"sim/flightmodel/position/local_v{axis}" for axis in "xyz"]
GYM_SINGLES = [
    "sim/cockpit2/radios/indicators/gps_dme_distance_nm",
    "sim/flightmodel/position/P",
    "sim/flightmodel/position/Q",
    "sim/flightmodel/position/R",
    "sim/flightmodel/controls/hstab1_elv2def",
    "sim/flightmodel/controls/vstab2_rud1def",
    "sim/time/total_running_time_sec",
    "sim/flightmodel2/gear/on_ground",
    "sim/flightmodel/engine/ENGN_running",
]
CLOCK = "sim/time/total_running_time_sec"
READ_14 = [
    *GYM_STATE,
    *GYM_SINGLES[1:4],
    *(f"sim/flightmodel/position/{name}" for name in ("theta", "phi", "psi", "elevation")),
    "sim/flightmodel/position/indicated_airspeed",
    "sim/flightmodel/position/vh_ind_fpm",
    CLOCK,
    "sim/flightmodel/engine/ENGN_running",
]
XPLANE_TURNS_PER_S = 10.0  # X-Plane runs in real time: a 10 Hz gym gets 10 turns a second


def gym_turn(client, action: list[float]) -> list[float]:
    """One step of the gym; the next action, from what it read (a wings-level, 3 deg nose-up
    hold stands in for the gym's policy, so the flight lasts the run)."""
    client.getCTRL()
    client.pauseSim(False)
    client.sendCTRL(action)
    time.sleep(0.0003)
    client.pauseSim(True)
    client.getDREFs(GYM_STATE)
    _, _, _, pitch, roll, _, _ = client.getPOSI()
    read = {name: client.getDREF(name)[0] for name in GYM_SINGLES}
    pitch_rate, roll_rate = read["sim/flightmodel/position/Q"], read["sim/flightmodel/position/P"]
    elevator = 0.05 * (3.0 - pitch) - 0.02 * pitch_rate
    aileron = -0.03 * roll - 0.01 * roll_rate
    return [max(-0.5, min(0.5, elevator)), max(-0.5, min(0.5, aileron)), 0.0, 0.8]


def gym_loop(client, seconds: float) -> tuple[float, float]:
    """Turns per second and simulated seconds per turn."""
    action = gym_turn(client, [0.0, 0.0, 0.0, 0.8])  # the first turn starts the episode
    clock = client.getDREF(CLOCK)[0]
    turns, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        action = gym_turn(client, action)
        turns += 1
    elapsed = time.perf_counter() - start
    return turns / elapsed, (client.getDREF(CLOCK)[0] - clock) / turns


def reads(client, seconds: float) -> float:
    """``getDREFs`` of 14 datarefs answered per second."""
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        rows = client.getDREFs(READ_14)
        count += 1
    assert all(rows), "a dataref read empty"
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--nasa-client", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--router", default="tcp/127.0.0.1:17519")
    parser.add_argument("--ports", type=int, nargs=2, default=[49109, 49110])
    args = parser.parse_args()
    xpc = load_nasa_client(args.nasa_client)
    with contextlib.ExitStack() as stack:
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        processes = [
            start_bridge(args.router, "xpc-lockstep", 1),
            start_bridge(args.router, "xpc-realtime", 1, "--realtime", "1.0"),
            start_adapter(args.router, "xpc-lockstep", args.ports[0]),
            start_adapter(args.router, "xpc-realtime", args.ports[1]),
        ]
        for process in processes:
            stack.callback(process.wait, 30)
            stack.callback(process.terminate)
        lockstep, realtime = (connect(xpc, port) for port in args.ports)
        turns_per_s, sim_s_per_turn = gym_loop(lockstep, args.seconds)
        lockstep_reads = reads(lockstep, args.seconds)
        realtime_reads = reads(realtime, args.seconds)
        for client in (lockstep, realtime):
            client.close()
    print("GYM_XPLANE_ML's step loop (NASA's client), lockstep bridge")
    print(f"  turns per second          : {turns_per_s:8.0f}")
    print(f"  simulated s per turn      : {sim_s_per_turn:8.3f}")
    print(f"  x X-Plane's real time     : {turns_per_s / XPLANE_TURNS_PER_S:8.1f}")
    print("getDREFs of 14 datarefs, answered per second")
    print(f"  lockstep bridge           : {lockstep_reads:8.0f}")
    print(f"  real-time bridge          : {realtime_reads:8.0f}")


if __name__ == "__main__":
    main()
