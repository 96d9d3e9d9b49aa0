"""Classical references on the seed task, side by side over the same seeded episodes:

* ``pid``: :class:`sim.baseline.PIDAutopilot` on c172p (what every evaluation prints);
* ``c172x``: JSBSim's own c172x autopilot (``c172ap.xml`` heading and altitude hold) on c172x,
  flown from a trimmed start with the trimmed throttle held, as c172x has no throttle loop.

    python bench/baseline.py --episodes 10
"""

from __future__ import annotations

import argparse

import numpy as np
from rich.console import Console
from rich.table import Table

from sim.baseline import PIDAutopilot
from sim.c172 import C172Env
from sim.flight import fly_episode, summarize


class C172xAutopilot:
    """Engages c172x's heading and altitude hold on ``env``'s target; sticks stay at zero."""

    def __init__(self, env: C172Env) -> None:
        self.env = env
        self.throttle: float | None = None

    def reset(self) -> None:
        self.throttle = None

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        sim, target = self.env.sim, self.env.target
        if self.throttle is None:  # first step: the trim has set the throttle
            self.throttle = 2.0 * sim["fcs/throttle-cmd-norm"] - 1.0
            sim["ap/heading_hold"] = 1
            sim["ap/altitude_hold"] = 1
        sim["ap/heading_setpoint"] = target.heading_deg
        # c172ap.xml holds altitude above ground; the terrain here is at sea level.
        sim["ap/altitude_setpoint"] = target.altitude_ft - sim["position/terrain-elevation-asl-ft"]
        return np.array([0.0, 0.0, 0.0, self.throttle], dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--task", default="hold", help="task preset (trim is forced on)")
    args = parser.parse_args()
    seeds = list(range(args.episodes))
    rows = []
    for name, aircraft in (("pid (c172p)", "c172p"), ("c172x autopilot (c172x)", "c172x")):
        env = C172Env(args.task, aircraft=aircraft, initial={"trim": True})
        policy = (
            PIDAutopilot(agent_hz=env.task.agent_hz) if aircraft == "c172p" else C172xAutopilot(env)
        )
        results = [
            summarize(fly_episode(env, policy, seed, agent_hz=env.task.agent_hz)) for seed in seeds
        ]
        env.close()
        rows.append((name, results))
    table = Table(title=f"'{args.task}' task with trim, seeds {seeds[0]}..{seeds[-1]}")
    for column in (
        "controller",
        "failures",
        "in band %",
        "in band last min %",
        "alt RMS ft",
        "hdg RMS deg",
        "max bank deg",
    ):
        table.add_column(column, justify="right")
    for name, results in rows:
        table.add_row(
            name,
            str(sum(r["outcome"] != "time_limit" for r in results)),
            *(
                f"{np.mean([r[key] for r in results]):.1f}"
                for key in (
                    "in_band_pct",
                    "in_band_last_min_pct",
                    "altitude_rms_ft",
                    "heading_rms_deg",
                    "max_bank_deg",
                )
            ),
        )
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
