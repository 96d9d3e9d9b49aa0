"""Stable-Baselines3's PPO learns the seed task's hold through X-Plane Connect alone.

:class:`XpcHoldEnv` is a small Gymnasium env that reaches the aircraft only as a gym written
for X-Plane does: NASA's own client (``--nasa-client``: nasa/XPlaneConnect's ``Python3/src``,
fetched, never committed) over UDP to ``skybridge xpc`` on a lockstep bridge. A step is
``sendCTRL``, then one ``getDREFs`` of the eleven datarefs it observes (the free-running loop
shape: the adapter takes the step at the read); a reset is ``sendPOSI`` and one ``sendDREFs``
of the start's velocity and rates, drawn by the env's own seeded generator from the seed task's
start (``hold-short``: 164 deg / 6000 ft, +-45 deg, +-300 ft, 100 +-10 kt). ``has_crashed``
ends an episode; 60 s truncate it, as ``hold-short``'s. The env builds the observation the
C172 env defines (:func:`sim.c172.observation_from_telemetry`) from the datarefs, and pays the
task's reward plus the seed task's training shaping (:data:`c172_seed_task_shaping`).

SB3's PPO trains on it with our PPO's settings where SB3 has them (1,024 steps an update,
minibatches of 256, 10 epochs, a learning rate falling from 3e-4 to 0, an initial action std
of 0.5, returns scaled: VecNormalize). Every ``--check-every`` steps the policy flies the
criterion (:mod:`agent.best_policy`: 0 crashes and >= 95 % in band over S1 seeds 0-19) in
process, as ``bench/train_c172.py`` checks every learner; at the end it also flies
``--xpc-episodes`` seeded 300 s episodes back through XPC. Printed: steps per second, the
simulated seconds per wall second against X-Plane's real time, and each check. The run's
folder (``runs/xpc-sb3-seed<seed>-<time>``) holds the policies, a JSON of the figures and a
PNG of the checks.

    python bench/xpc_sb3.py --nasa-client PATH [--budget 400000] [--check-every 100000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from hosts import start_bridge
from nasa_client import connect, load_nasa_client, start_adapter
from train_c172 import Clock, Run, check, normalizer_path

from agent.agent_sims import c172_seed_task_shaping
from agent.best_policy import meets_criterion
from bridge.session import open_session
from sim.c172 import observation_from_telemetry
from sim.fdm import isa_density_ratio
from sim.tasks import TASKS, reward
from sim.units import FPS_PER_KT, M_PER_FT

TASK = TASKS["hold-short"]
AGENT_HZ = 10.0  # the task's agent steps a second: X-Plane's real time is 10 of them
POSITION = "sim/flightmodel/position/"
OBSERVED = [
    *(POSITION + name for name in ("P", "Q", "R", "elevation", "theta", "phi", "psi")),
    *(POSITION + f"local_v{axis}" for axis in "xyz"),
    "sim/flightmodel2/misc/has_crashed",
]
START_MOTION = [
    *(POSITION + f"local_v{axis}" for axis in "xyz"),
    *(POSITION + axis for axis in "PQR"),
]
PROGRESS_EVERY = 10_000  # steps between progress lines
# Our PPO's settings (agent/ppo.py, agent/agent_sims.py) where SB3 has them: 16 envs x 64 steps
# an update there, 1,024 steps of the one env here.
SB3_PPO_SETTINGS: dict[str, Any] = {
    "n_steps": 1024,
    "batch_size": 256,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "policy_kwargs": {"log_std_init": math.log(0.5)},
}


class XpcHoldEnv(gym.Env[np.ndarray, np.ndarray]):
    """The seed task's hold, flown over X-Plane Connect with NASA's client ``client``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(11,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def __init__(self, client, episode_steps: int = round(TASK.episode_s * AGENT_HZ)) -> None:
        self.client, self.episode_steps = client, episode_steps
        self._obs = np.zeros(11, dtype=np.float32)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start, target, rng = TASK.initial, TASK.target, self.np_random

        def jitter(width: float) -> float:
            return float(rng.uniform(-width, width))

        altitude_ft = target.altitude_ft + jitter(start.altitude_jitter_ft)
        heading = (target.heading_deg + jitter(start.heading_jitter_deg)) % 360.0
        pitch = start.pitch_deg + jitter(start.pitch_jitter_deg)
        roll = start.roll_deg + jitter(start.roll_jitter_deg)
        kcas = start.airspeed_kcas + jitter(start.airspeed_jitter_kts)
        tas_mps = kcas * FPS_PER_KT * M_PER_FT / math.sqrt(isa_density_ratio(altitude_ft))
        psi = math.radians(heading)
        self.client.sendPOSI(
            [start.latitude_deg, start.longitude_deg, altitude_ft * M_PER_FT, pitch, roll, heading]
        )
        # Level flight along the heading (x east, y up, z south), without rotation.
        motion = [tas_mps * math.sin(psi), 0.0, -tas_mps * math.cos(psi), 0.0, 0.0, 0.0]
        self.client.sendDREFs(START_MOTION, motion)  # scalars: its list packing is broken
        self._steps = 0
        self._obs, _ = self._read()
        return self._obs, {}

    def step(self, action: np.ndarray):
        aileron, elevator, rudder, throttle = np.clip(action, -1.0, 1.0).tolist()
        self.client.sendCTRL([elevator, aileron, rudder, 0.5 * (throttle + 1.0)])
        previous = self._obs
        self._obs, crashed = self._read()
        self._steps += 1
        altitude_error, heading_error = float(self._obs[9]), float(self._obs[10])
        in_band = abs(altitude_error) <= TASK.bands.altitude_ft
        in_band = in_band and abs(heading_error) <= TASK.bands.heading_deg
        if crashed:
            step_reward = TASK.reward.failure_reward
        else:
            step_reward = reward(altitude_error, heading_error, TASK.reward)
            step_reward += float(c172_seed_task_shaping(previous[None], self._obs[None], {})[0])
        truncated = not crashed and self._steps >= self.episode_steps
        return self._obs, step_reward, crashed, truncated, {"in_band": in_band and not crashed}

    def _read(self) -> tuple[np.ndarray, bool]:
        p, q, r, elevation_m, theta, phi, psi, vx, vy, vz, crashed = (
            row[0] for row in self.client.getDREFs(OBSERVED)
        )
        record = {
            "roll_rate_dps": p,
            "pitch_rate_dps": q,
            "yaw_rate_dps": r,
            "altitude_ft": elevation_m / M_PER_FT,
            "pitch_deg": theta,
            "roll_deg": phi,
            "heading_true_deg": psi,
            "velocity_north_fps": -vz / M_PER_FT,
            "velocity_east_fps": vx / M_PER_FT,
            "velocity_down_fps": -vy / M_PER_FT,
            "target_altitude_ft": TASK.target.altitude_ft,
            "target_heading_deg": TASK.target.heading_deg,
        }
        return observation_from_telemetry(record), crashed == 1.0


def fly_over_xpc(model, normalizer, env: XpcHoldEnv, episodes: int) -> dict[str, Any]:
    """``episodes`` seeded 300 s flights of the deterministic policy through XPC."""
    env.episode_steps = round(TASKS["hold"].episode_s * AGENT_HZ)
    crashes, in_band = 0, []
    for seed in range(episodes):
        obs, _ = env.reset(seed=10_000 + seed)
        flags = []
        while True:
            action, _ = model.predict(normalizer.normalize_obs(obs), deterministic=True)
            obs, _, crashed, truncated, info = env.step(action)
            flags.append(info["in_band"])
            if crashed or truncated:
                break
        crashes += crashed
        in_band.append(100.0 * float(np.mean(flags)))
    return {"episodes": episodes, "crashes": crashes, "in_band_pct": float(np.mean(in_band))}


def plot_checks(run: Run, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [s for s, _, _ in run.checks]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(steps, [band for _, _, band in run.checks], marker="o", label="in band, S1 0-19")
    ax.axhline(95.0, color="grey", linestyle="--", label="criterion (95 %, 0 crashes)")
    for s, crashes, band in run.checks:
        if crashes:
            ax.annotate(f"{crashes} crashed", (s, band), textcoords="offset points", xytext=(4, 4))
    ax.set(xlabel="steps through XPC", ylabel="% of time in band", ylim=(0, 100))
    ax.set_title("SB3 PPO trained over X-Plane Connect (skybridge xpc, lockstep)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--nasa-client", type=Path, required=True)
    parser.add_argument("--budget", type=int, default=400_000)
    parser.add_argument("--check-every", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--xpc-episodes", type=int, default=5)
    parser.add_argument("--eval-workers", type=int, default=2)
    parser.add_argument("--router", default="tcp/127.0.0.1:17521")
    parser.add_argument("--port", type=int, default=49111)
    args = parser.parse_args()
    if args.budget < 1 or args.check_every < 1 or args.xpc_episodes < 0:
        parser.error("--budget and --check-every must be positive, --xpc-episodes not negative")
    torch.set_num_threads(1)
    xpc = load_nasa_client(args.nasa_client)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import LinearSchedule
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    folder = Path("runs") / time.strftime(f"xpc-sb3-seed{args.seed}-%Y%m%d-%H%M%S")
    folder.mkdir(parents=True)
    run = Run("sb3-ppo-xpc", folder)
    with contextlib.ExitStack() as stack:
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        # No time limit on the bridge: the env truncates, and resets by POSI as X-Plane gyms do.
        bridge = ["--sim", "c172:hold-short", "--episode-s", "86400"]
        processes = [
            start_bridge(args.router, "xpc-sb3", 1, *bridge),
            start_adapter(args.router, "xpc-sb3", args.port),
        ]
        for process in processes:
            stack.callback(process.wait, 30)
            stack.callback(process.terminate)
        client = connect(xpc, args.port)
        stack.callback(client.close)
        env = XpcHoldEnv(client)
        envs = VecNormalize(DummyVecEnv([lambda: env]), gamma=SB3_PPO_SETTINGS["gamma"])
        envs.seed(args.seed)
        model = PPO(
            "MlpPolicy",
            envs,
            learning_rate=LinearSchedule(3e-4, 0.0, 1.0),
            seed=args.seed,
            device="cpu",
            **SB3_PPO_SETTINGS,
        )
        clock = Clock()

        def save(path: Path) -> Path:
            model.save(path.with_suffix(".zip"))
            envs.save(normalizer_path(path.with_suffix(".zip")))
            return path.with_suffix(".zip")

        class Checks(BaseCallback):
            next_check, next_progress = args.check_every, PROGRESS_EVERY

            def _on_step(self) -> bool:
                if self.num_timesteps >= self.next_progress:
                    self.next_progress += PROGRESS_EVERY
                    rate = self.num_timesteps / clock.elapsed()
                    print(f"  {self.num_timesteps:,} steps, {rate:,.0f} steps/s", flush=True)
                if self.num_timesteps >= self.next_check:
                    self.next_check += args.check_every
                    check(run, clock, self.num_timesteps, save, args.eval_workers)
                return True

        print(f"SB3 PPO through skybridge xpc, {args.budget:,} steps, seed {args.seed}", flush=True)
        model.learn(args.budget, callback=Checks())
        run.train_s, run.steps = clock.elapsed(), model.num_timesteps
        final = save(folder / f"{run.name}-final")
        envs.training = False
        over_xpc = fly_over_xpc(model, envs, env, args.xpc_episodes)
    met = [steps for steps, crashes, band in run.checks if meets_criterion(crashes, band)]
    sim_per_wall = run.steps_per_s / AGENT_HZ
    figures = {
        "budget": args.budget,
        "seed": args.seed,
        "steps": run.steps,
        "train_s": run.train_s,
        "steps_per_s": run.steps_per_s,
        "x_xplane_real_time": sim_per_wall,
        "xplane_hours_for_the_budget": args.budget / AGENT_HZ / 3600.0,
        "checks": [{"steps": s, "crashes": c, "in_band_pct": b} for s, c, b in run.checks],
        "criterion_steps": run.criterion_steps,
        "criterion_train_s": run.criterion_s,
        "final_policy": str(final),
        "over_xpc": over_xpc,
    }
    (folder / "figures.json").write_text(json.dumps(figures, indent=2))
    plot_checks(run, folder / "checks.png")
    print(f"  steps per second (training, checks left out): {run.steps_per_s:8.0f}")
    print(f"  x X-Plane's real time (10 steps a second)   : {sim_per_wall:8.1f}")
    hours = figures["xplane_hours_for_the_budget"]
    print(f"  the budget in X-Plane, at real time          : {hours:8.1f} h")
    if met:
        print(f"  criterion first met at {met[0]:,} steps ({run.criterion_s:.0f} s of training)")
    else:
        print("  criterion not met at any check")
    print(
        f"  over XPC, {over_xpc['episodes']} seeded 300 s flights: {over_xpc['crashes']} crashed, "
        f"{over_xpc['in_band_pct']:.1f} % in band"
    )
    print(f"  figures: {folder / 'figures.json'}, {folder / 'checks.png'}")


if __name__ == "__main__":
    main()
