"""``skybridge agent train``: train an on-policy agent, in-process or over the bus, or MADDPG
on the swarm sim's batched worlds.

The C172 learns with a2c or ppo, flying the controls behind a reference governor (``--sim
c172``) or as a learned outer loop on the PID baseline (``--sim c172-residual``, the shipped
policy; agent.residual); the drone with reinforce, ac, gae or ppo (agent.trainer); the
swarm (``--sim swarm:exp1`` ... ``swarm:exp10``) with maddpg (agent.maddpg).

Writes into the run folder (default ``runs/train-<algo>-<time>``):

* ``checkpoint.pt``: the whole training state, every ``--checkpoint-every`` updates, at the end
  and on SIGTERM / Ctrl-C (always write-then-rename: a crash never leaves a torn file);
  ``--resume`` continues from it with the same networks, optimiser, normaliser and step count
  (MADDPG's checkpoint leaves out its replay buffer, which a resumed run refills);
* ``policy.pt``: the actor and its normaliser, for ``agent fly`` / ``agent eval`` /
  :func:`agent.load_policy`;
* ``curves.png`` and ``history.json``: return, time in band and losses per update;
* ``events.out.tfevents.*``: the same figures as TensorBoard scalars, with the learning rate,
  the actor's standard deviation, steps/s and MADDPG's per-agent figures
  (:mod:`agent.tensorboard_log`; ``tensorboard --logdir runs/``), flushed every 10 s;
* with ``--eval-every STEPS`` (the C172): ``best.pt``, the best of the deterministic policy's
  evaluations in S1 every STEPS steps, and ``evaluations.json``, every evaluation. The first
  evaluation that meets the seed task's criterion also applies the learner's
  ``criterion_lr_factor`` (:class:`agent.onpolicy.OnPolicyConfig`).

Each update's figures are published on the bus as ``TrainingMetrics`` on
``<prefix>/agent/<name>/metrics``.

Over the bus (``--remote``) a bridge that dies (even by kill -9) is noticed within a second:
the trainer prints ``bridge B lost in update U (global step G); waiting for it to come back``
and waits until a bridge of the same name (``skybridge bridge --name B``) is back, then
carries on. The step count stays exact: every vector step counts ``--num-envs`` steps once,
the step cut by the loss included, and no step is repeated, so the run ends at the same
``--steps`` as without the loss. The cut step is no transition (no action reached a sim): it
is masked out of the losses like an autoreset step, the cut episodes are truncated at the
last step their bridge answered and left out of the episode figures, and the next step
starts new episodes on the bridge that came back (see :mod:`agent.onpolicy`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from agent import maddpg
from agent.agent_sims import AGENT_SIMS, parse_agent_sim
from agent.best_policy import (
    BEST_POLICY_NAME,
    CRITERION_EPISODES,
    CRITERION_IN_BAND_PCT,
    BestPolicy,
)
from agent.governor import GovernedVectorEnv
from agent.plots import plot_training
from agent.residual import ResidualVectorEnv
from agent.tensorboard_log import TensorBoardLog
from agent.trainer import (
    ALGORITHMS,
    Trainer,
    load_checkpoint,
    make_config,
    merge_settings,
    parse_overrides,
)
from bridge.client import RemoteVectorEnv
from bridge.embedded import embedded_router
from bridge.options import add_bus_arguments, bus_argv, open_bus_session, stop_on_signals
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT, AgentKeys, TrainingMetrics, encode
from recordings.process import (
    RecordingFailed,
    add_record_argument,
    recording_process,
    reports_recording_failure,
)
from sim import swarm
from skybridge.bridge import bridge_processes, worker_counts
from skybridge.console import error

CHECKPOINT_NAME = "checkpoint.pt"
POLICY_NAME = "policy.pt"
EVALUATED_SIMS = ("c172", "c172-residual")  # their policies fly S1 for --eval-every
BRIDGES_START_S = 60.0  # --bridges: how long the bridges it starts may take to appear


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train an on-policy agent on a sim, in-process or over the bus (--remote), or "
        "MADDPG on the swarm",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--sim",
        default="c172",
        metavar="NAME[:VARIANT]",
        help="sim and task variant to train on (default c172, on its "
        f"{AGENT_SIMS['c172'].train_variant!r} task, or any C172 task; c172-residual: the "
        "same, as a learned outer loop on the PID baseline; drone: its 'random' spawn, "
        "or 'fixed-spawn'; swarm:exp1 ... swarm:exp10)",
    )
    parser.add_argument(
        "--algo",
        choices=sorted({*ALGORITHMS, "maddpg"}),
        default="ppo",
        help="default ppo; c172: a2c or ppo; drone: reinforce, ac, gae or ppo; swarm: maddpg",
    )
    parser.add_argument(
        "--remote",
        action="store_true",
        help="train on bridged instances over the bus (RemoteVectorEnv) instead of in-process",
    )
    parser.add_argument(
        "--bridges",
        type=int,
        nargs="?",
        const=os.cpu_count() or 1,
        default=None,
        metavar="K",
        help="with --remote: start K bridge processes for the training (NAME-bridge-0 ..), "
        "the envs spread over them, and stop them at the end; K left out: one a core "
        f"({os.cpu_count()} here: the trainer waits while they step). Without a router at "
        "--connect, one is hosted here",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total environment steps (default 1e6; drone: per algorithm, "
        "agent.agent_sims.DRONE_STEPS)",
    )
    parser.add_argument(
        "--num-envs",
        type=int,
        default=None,
        help="parallel envs (default 16; drone 64-256; maddpg: batched worlds, default 50)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of networks and envs")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override an algorithm setting, e.g. --set learning_rate=1e-3 (repeatable)",
    )
    parser.add_argument("--run-dir", type=Path, default=None, metavar="DIR", help="run folder")
    parser.add_argument(
        "--resume",
        action="store_true",
        help=f"continue from DIR/{CHECKPOINT_NAME} (needs --run-dir)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=50,
        metavar="UPDATES",
        help="write a checkpoint every this many updates (maddpg: rounds of episodes; default 50)",
    )
    parser.add_argument(
        "--export",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"also write the final policy here (as DIR/{POLICY_NAME}), e.g. "
        "agent/policies/c172.pt",
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="STEPS",
        help=f"c172: every STEPS steps fly the deterministic policy in S1 and keep the best as "
        f"DIR/{BEST_POLICY_NAME} (fewest crashes, then most time in band); the first of at "
        f"least {CRITERION_EPISODES} episodes that meets the seed task's criterion (0 crashes, "
        f">= {CRITERION_IN_BAND_PCT:.0f} %% in band) applies the learner's "
        "criterion_lr_factor",
    )
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=20,
        metavar="N",
        help="seeded S1 episodes (seeds 0 .. N-1) per --eval-every evaluation (default 20)",
    )
    parser.add_argument("--name", default="trainer", help="agent name on the bus")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_record_argument(parser)
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def build_maddpg(args: argparse.Namespace) -> maddpg.MADDPG:
    """MADDPG on ``--sim swarm:expK``, new or resumed."""
    if args.remote:
        raise ValueError("maddpg trains on in-process batched worlds; --remote is for a2c / ppo")
    name, _, variant = args.sim.partition(":")
    if name != "swarm":
        raise ValueError(f"maddpg learns the swarm sim (--sim swarm:exp1 ... exp10), not {name!r}")
    checkpoint = args.run_dir / CHECKPOINT_NAME
    if args.resume:
        if not checkpoint.is_file():
            raise ValueError(f"--resume: no checkpoint at {checkpoint}")
        return maddpg.MADDPG.from_state(maddpg.load_checkpoint(checkpoint))
    overrides = parse_overrides(args.set)
    if args.num_envs is not None:
        overrides["num_envs"] = args.num_envs
    config = maddpg.make_config(**overrides)
    return maddpg.MADDPG(swarm.make_config(variant or "exp9"), config, args.seed)


def build(
    args: argparse.Namespace,
    stack: contextlib.ExitStack,
    on_wait: Callable[[str, bool], None] | None = None,
) -> tuple[Trainer | maddpg.MADDPG, Any]:
    """The trainer (new or resumed) and the open bus session; sets ``args.steps`` if unset.
    ``on_wait`` hears of a lost bridge and of its return (``RemoteVectorEnv``'s)."""
    if args.algo == "maddpg":
        args.steps = 1_000_000 if args.steps is None else args.steps
        trainer = build_maddpg(args)
        session = open_bus_session(args)
        stack.callback(session.close)
        return trainer, session
    agent_sim, variant = parse_agent_sim(args.sim)
    if args.steps is None:
        args.steps = agent_sim.steps.get(args.algo, 1_000_000)
    session = open_bus_session(args)
    stack.callback(session.close)
    checkpoint = args.run_dir / CHECKPOINT_NAME
    if args.resume:
        if not checkpoint.is_file():
            raise ValueError(f"--resume: no checkpoint at {checkpoint}")
        state = load_checkpoint(checkpoint)
        num_envs = state["config"]["num_envs"]
    else:
        if args.algo not in agent_sim.algos:
            raise ValueError(
                f"{agent_sim.name} learns with {list(agent_sim.algos)}, not {args.algo}"
            )
        overrides = merge_settings(agent_sim.settings.get(args.algo, {}), parse_overrides(args.set))
        if args.num_envs is not None:
            overrides["num_envs"] = args.num_envs
        config = make_config(args.algo, **overrides)
        num_envs = config.num_envs
    if args.remote:
        bridge_sim = agent_sim.bridge_sim or agent_sim.name
        names = None
        if args.bridges is not None:
            if args.bridges > num_envs:
                raise ValueError(f"--bridges {args.bridges}: more bridges than the {num_envs} envs")
            names = [f"{args.name}-bridge-{k}" for k in range(args.bridges)]
            argv = [*bus_argv(args), f"--prefix={args.prefix}"]
            counts = worker_counts(num_envs, args.bridges)
            stack.enter_context(bridge_processes(f"{bridge_sim}:{variant}", counts, names, argv))
        envs = RemoteVectorEnv(
            bridge_sim,
            num_envs,
            session=session,
            prefix=args.prefix,
            bridges=names,
            wait=True,
            on_wait=on_wait,
            discover_timeout=5.0 if names is None else BRIDGES_START_S,
        )
    else:
        envs = agent_sim.make_envs(variant, num_envs)
    if agent_sim.governor is not None:
        envs = GovernedVectorEnv(envs, agent_sim.governor)
    if agent_sim.residual is not None:
        envs = ResidualVectorEnv(envs, agent_sim.residual)
    stack.callback(envs.close)
    if args.resume:
        return Trainer.from_state(state, envs, agent_sim.shaping), session
    trainer = Trainer(
        envs,
        args.algo,
        config,
        args.seed,
        observation_bounds=agent_sim.observation_bounds,
        shaping=agent_sim.shaping,
        magnitudes=agent_sim.magnitudes,
    )
    return trainer, session


@reports_recording_failure
def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.resume and args.run_dir is None:
        return error(console, "--resume needs --run-dir")
    if (args.steps is not None and args.steps < 1) or args.checkpoint_every < 1:
        return error(console, "--steps and --checkpoint-every must be >= 1")
    if (args.eval_every is not None and args.eval_every < 1) or args.eval_episodes < 1:
        return error(console, "--eval-every and --eval-episodes must be >= 1")
    if args.eval_every is not None and args.sim.partition(":")[0] not in EVALUATED_SIMS:
        return error(console, f"--eval-every flies S1: it is for {list(EVALUATED_SIMS)}")
    if args.bridges is not None and (not args.remote or args.bridges < 1):
        return error(console, "--bridges K starts K >= 1 bridges for --remote training")
    args.run_dir = args.run_dir or Path("runs") / time.strftime(f"train-{args.algo}-%Y%m%d-%H%M%S")
    torch.set_num_threads(1)  # small networks: threads only contend with the sims

    def report_bridge(bridge: str, back: bool) -> None:  # called while training, once built
        if back:
            console.print(f"bridge {bridge} is back; carrying on")
        else:
            console.print(
                f"bridge {bridge} lost in update {trainer.updates + 1} "
                f"(global step {trainer.global_step:,}); waiting for it to come back"
            )

    with contextlib.ExitStack() as stack:
        try:
            hosting = (args.record is not None and not args.remote) or args.bridges is not None
            if hosting and args.zenoh_config is None:
                # In-process envs need no router, but the recorder reaches this session
                # through one, and so do the bridges --bridges starts: host it where the
                # session connects, or join the one there.
                stack.enter_context(embedded_router((args.connect or [DEFAULT_ROUTER_ENDPOINT])[0]))
            trainer, session = build(args, stack, report_bridge)
            stack.enter_context(
                recording_process(args.record, session, bus_argv(args), args.prefix)
            )
        except (ValueError, RecordingFailed) as exc:
            return error(console, exc)
        keys = AgentKeys(args.name, args.prefix)
        token = session.liveliness().declare_token(keys.base)
        stack.callback(token.undeclare)
        metrics = session.declare_publisher(keys.metrics)
        stack.callback(metrics.undeclare)
        # A resumed run drops what an earlier try wrote after its last checkpoint.
        purge_step = trainer.global_step + 1 if args.resume else None
        tensorboard = TensorBoardLog(args.run_dir, purge_step)
        stack.callback(tensorboard.close)
        stop = threading.Event()
        stack.callback(stop_on_signals(stop))
        checkpoint = args.run_dir / CHECKPOINT_NAME
        metadata = policy_metadata(args.sim, trainer)
        best = None
        if args.eval_every is not None:
            make = BestPolicy.resumed if args.resume else BestPolicy
            best = make(args.run_dir, args.eval_every, args.eval_episodes, metadata)
        where = "over the bus" if args.remote else "in-process"
        console.print(
            f"training {trainer.algo} on {args.sim} {where}, {trainer.config.num_envs} envs, "
            f"from step {trainer.global_step:,} to {args.steps:,}; run folder {args.run_dir}"
        )
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[figures]}"),
            TimeElapsedColumn(),
            console=console,
            disable=args.quiet,
        ) as progress:
            bar = progress.add_task(
                trainer.algo, total=args.steps, completed=trainer.global_step, figures=""
            )

            def on_update(record: dict[str, Any]) -> None:
                metrics.put(encode(metrics_message(args.name, trainer.algo, record)))
                tensorboard(record)
                progress.update(bar, completed=record["global_step"], figures=describe(record))
                if record["update"] % args.checkpoint_every == 0:
                    trainer.save_checkpoint(checkpoint)
                if best is not None and best.due(record["global_step"]):
                    figures = best(trainer)
                    console.print(
                        f"step {figures['global_step']:,}: S1 {figures['crashes']} crashes, "
                        f"{figures['in_band_pct']:.1f} % in band"
                        + (f" (best so far: {BEST_POLICY_NAME})" if figures["best"] else "")
                    )

            trainer.train(args.steps, on_update, should_stop=stop.is_set)
        trainer.save_checkpoint(checkpoint)
        policy = trainer.save_policy(args.run_dir / POLICY_NAME, **metadata)
        if args.export is not None:
            trainer.save_policy(args.export, **metadata)
        (args.run_dir / "history.json").write_text(json.dumps(trainer.history))
        curves = plot_training(
            trainer.history, args.run_dir / "curves.png", f"{trainer.algo} on {args.sim}"
        )
    if stop.is_set():
        console.print(
            f"stopped by a signal at step {trainer.global_step:,}; checkpoint {checkpoint} "
            "(--resume continues)"
        )
    console.print(f"policy {policy}, curves {curves}, checkpoint {checkpoint}")
    return 0


def policy_metadata(sim_name: str, trainer: Any) -> dict[str, Any]:
    """What a policy file carries besides its networks: its name, and the governor or residual
    it flies behind."""
    metadata: dict[str, Any] = {"name": f"{sim_name}-{trainer.algo}"}
    envs = getattr(trainer, "envs", None)
    if isinstance(envs, GovernedVectorEnv):
        metadata["governor"] = dataclasses.asdict(envs.governor.config)
    if isinstance(envs, ResidualVectorEnv):
        metadata["residual"] = dataclasses.asdict(envs.config)
    return metadata


def describe(record: dict[str, Any]) -> str:
    if record["mean_return"] is None:
        return f"{record['steps_per_s']:,.0f} steps/s"
    if record.get("success_pct") is not None:
        return (
            f"return {record['mean_return']:.1f}  success {record['success_pct']:.0f}%  "
            f"{record['steps_per_s']:,.0f} steps/s"
        )
    if record["in_band_pct"] is None:
        return f"return {record['mean_return']:.1f}  {record['steps_per_s']:,.0f} steps/s"
    return (
        f"return {record['mean_return']:.1f}  in band {record['in_band_pct']:.0f}%  "
        f"failures {record['failures']}  {record['steps_per_s']:,.0f} steps/s"
    )


def metrics_message(agent: str, algo: str, record: dict[str, Any]) -> TrainingMetrics:
    return TrainingMetrics(
        agent=agent,
        algo=algo,
        update=record["update"],
        global_step=record["global_step"],
        stamp_ns=time.time_ns(),
        steps_per_s=record["steps_per_s"],
        episodes=record["episodes"],
        mean_return=record["mean_return"],
        mean_length=record["mean_length"],
        in_band_pct=record["in_band_pct"],
        losses=record["losses"],
    )
