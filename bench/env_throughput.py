"""Agent steps/s of the registered C172 env against a bare JSBSim loop, measured side by side.

Both loops integrate c172p at 120 Hz and act at 10 Hz (12 JSBSim steps per agent step), write
the same four control properties and read the same twelve state properties per agent step, and
reset to the same initial conditions every 600 agent steps. They fly bit-identical trajectories
(checked at the end), so JSBSim does the same work in both; the cost of a JSBSim step depends
on the flight state, so anything less would compare different work. The bare loop is raw
``jsbsim.FGFDMExec`` calls through the same bound property nodes the env uses (the fastest access
JSBSim's Python API has), with the control values mapped beforehand; the env is
``gymnasium.make("skybridge/C172-v0")`` with its default wrappers, taking numpy actions and
returning numpy observations. Rounds alternate A/B so that machine noise hits both alike; the
ratio quoted is the median of the per-round ratios, with their quartiles.

    python bench/env_throughput.py [--rounds 15] [--steps 3000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import gymnasium as gym
import jsbsim
import numpy as np

import sim
from sim.c172 import CONTROL_PROPERTIES, FAILURE_PROPERTIES, STATE_PROPERTIES, action_to_controls
from sim.fdm import InitialState
from sim.tasks import make_task

EPISODE_STEPS = 600
TASK = make_task("hold-trimmed", initial={"trim": False}, episode_s=EPISODE_STEPS / 10)
SUBSTEPS = 12
READS = STATE_PROPERTIES + FAILURE_PROPERTIES


def actions(count: int) -> np.ndarray:
    """Gentle random stick inputs around cruise, so that no episode ends early."""
    rng = np.random.default_rng(0)
    base = np.array([0.0, 0.05, 0.0, 0.5], dtype=np.float32)
    return (base + rng.uniform(-0.02, 0.02, size=(count, 4))).astype(np.float32)


def bare_loop(
    steps: int, control_rows: list[list[float]], ic_file: str
) -> tuple[float, list[float]]:
    jsbsim.FGJSBBase().debug_lvl = 0
    fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
    fdm.set_debug_level(0)
    fdm.load_model("c172p")
    fdm.set_dt(1.0 / 120.0)
    fdm.load_ic(ic_file, False)
    fdm.run_ic()
    nodes = fdm.get_property_manager()
    setters = [nodes.get_node(name).set_double_value for name in CONTROL_PROPERTIES]
    getters = [nodes.get_node(name).get_double_value for name in READS]
    start = time.perf_counter()
    for step in range(steps):
        if step % EPISODE_STEPS == 0:
            fdm.load_ic(ic_file, False)
            fdm["ic/vw-mag-fps"] = 0.0  # as the env's reset writes its (calm) wind
            fdm["ic/vw-dir-deg"] = (TASK.weather.wind_from_deg + 180.0) % 360.0
            fdm.reset_to_initial_conditions(0)
            fdm["propulsion/set-running"] = -1
            fdm["fcs/mixture-cmd-norm"] = 1.0
        for setter, value in zip(setters, control_rows[step], strict=True):
            setter(value)
        for _ in range(SUBSTEPS):
            fdm.run()
        state = [get() for get in getters]
    elapsed = time.perf_counter() - start
    return steps / elapsed, state


def env_loop(steps: int, action_array: np.ndarray) -> tuple[float, list[float]]:
    env = gym.make(sim.C172_ENV_ID, task=TASK)
    env.reset(seed=0)
    start = time.perf_counter()
    for step in range(steps):
        _, _, terminated, truncated, _ = env.step(action_array[step])
        if (terminated or truncated) and step + 1 < steps:
            env.reset()
    elapsed = time.perf_counter() - start
    state = [env.unwrapped.sim[name] for name in READS]
    env.close()
    return steps / elapsed, state


def write_ic_file(folder: str) -> str:
    """The initial conditions the env's reset loads, for the bare loop to load too."""
    initial, target = TASK.initial, TASK.target
    state = InitialState(
        initial.latitude_deg,
        initial.longitude_deg,
        target.altitude_ft,
        target.heading_deg,
        initial.pitch_deg,
        initial.roll_deg,
        initial.airspeed_kcas,
    )
    path = os.path.join(folder, "ic.xml")
    with open(path, "w") as f:
        f.write(state.to_ic_xml())
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--steps", type=int, default=3000, help="agent steps per loop per round")
    args = parser.parse_args()
    action_array = actions(args.steps)
    control_rows = [list(action_to_controls(row)) for row in action_array]  # what the env writes
    bare, env = [], []
    with tempfile.TemporaryDirectory() as folder:
        ic_file = write_ic_file(folder)
        for _ in range(args.rounds):
            rate, bare_state = bare_loop(args.steps, control_rows, ic_file)
            bare.append(rate)
            rate, env_state = env_loop(args.steps, action_array)
            env.append(rate)
    if bare_state != env_state:
        raise SystemExit(f"the loops flew different trajectories:\n{bare_state}\n{env_state}")
    ratios = [e / b for e, b in zip(env, bare, strict=True)]
    print(
        f"env_throughput: c172p, 120 Hz sim / 10 Hz agent, "
        f"{args.rounds} rounds x {args.steps} steps"
    )
    print(f"  bare JSBSim loop    : {statistics.median(bare):9.0f} agent steps/s (median)")
    print(f"  gymnasium.make env  : {statistics.median(env):9.0f} agent steps/s (median)")
    quartiles = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
    print(
        f"  ratio env / bare    : {statistics.median(ratios):9.3f} "
        f"(median of {len(ratios)} rounds; quartiles {quartiles[0]:.3f} .. {quartiles[2]:.3f})"
    )
    print("  final states equal  : yes (same JSBSim work in both loops)")


if __name__ == "__main__":
    main()
