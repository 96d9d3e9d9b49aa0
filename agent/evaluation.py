"""The seeded scenario suite: any policy beside the PID baseline, in one table and one JSON.

Scenarios (:data:`SCENARIOS`), each a task preset of :mod:`sim.tasks` flown on c172p:

* ``S1``, the seed task (``hold``): hold 164 deg / 6000 ft from random offsets (+-300 ft,
  +-45 deg, with airspeed, roll and pitch jitter), calm air, 5 minutes;
* ``S2``, target steps (``steps``): 8 commanded changes in 10 minutes (heading +-10..180 deg,
  altitude +-200..2000 ft), calm air;
* ``S3`` (``steps-turbulent``): S2 in moderate Milspec turbulence with a 15 kt wind;
* the robustness suite (:data:`ROBUST_SCENARIOS`, ``--suite robust``): S1 in severe and
  extreme turbulence, through a microburst, with reduced elevator or aileron effectiveness,
  heavy, at the CG limits, with 70 % power or faulty sensors, and larger, faster target steps
  than S2's (:data:`sim.tasks.ROBUST_TASKS` cites the source of each strength).

Every policy flies the same seeds in every scenario (episode ``k`` resets with seed
``first_seed + k``), so the comparison is paired. A policy is anything with
``act(obs, deterministic=True)`` and optionally ``reset()`` (:class:`sim.flight.Policy`); one
whose ``batched`` attribute is true also maps an ``(N, 11)`` batch to ``(N, 4)`` actions, and
then flies a whole chunk of episodes in lockstep, one ``act`` call per step for all of them. It
must then keep no state across steps: one instance serves every episode of the chunk. The env
is deterministic given the seed, so this gives the same flights as one episode at a time
(as long as the policy maps each row of a batch exactly as it maps that row alone).

Per-episode figures (:class:`sim.flight.EpisodeFigures`) are defined once, in :mod:`sim.flight`,
and ``skybridge up`` and ``agent fly`` report the same.

Aggregates over a scenario's episodes (:class:`Figures`): ``crashes`` (count),
``in_band_pct`` and ``heading_5deg_pct`` (means over episodes), ``altitude_rms_ft`` and
``heading_rms_deg`` (RMS over all steps of all episodes pooled), ``settled_pct`` (% of all
responses that settled), ``settle_median_s``, ``settle_p90_s``, ``settle_mean_s`` (over
settled responses; numpy's linear-interpolation percentile), ``altitude_overshoot_ft`` and
``heading_overshoot_deg`` (means over all responses), ``max_bank_max_deg`` and
``max_bank_mean_deg`` (the maximum and mean of the episodes' ``max_bank_deg``) and
``smoothness`` (mean over episodes) and ``held_pct`` (% of episodes that held, in tasks without
target steps). A figure with nothing to average over is ``None``.

Episodes are split into contiguous chunks of at most 10 seeds, the same chunks whatever the
number of workers (a batched policy sees the same batches), flown in ``workers`` processes (the
``spawn`` context; ``workers=1`` flies in this process). Policies travel to the workers as a
picklable :class:`PolicySpec` and are loaded there (:func:`load`): ``"pid"`` is the PID
baseline at the scenario's agent rate, a ``"file"`` spec is ``loader(spec.path)``, e.g.
``loader=agent.load_policy`` (a module-level function, so that it pickles)::

    suite = evaluate_suite(
        {"policy": PolicySpec("file", "agent/policies/c172.pt"), "pid": PID_BASELINE},
        episodes=100,
        loader=load_policy,
        progress=True,
    )
    Console().print(*render_tables(suite))
    json.dumps(suite.to_json())
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from rich.progress import Progress
from rich.table import Table

from bridge.client import RemoteEnv
from bridge.embedded import hosted_bridge
from bridge.protocol import DEFAULT_PREFIX
from bridge.session import open_session
from sim.baseline import PIDAutopilot
from sim.c172 import C172Env
from sim.flight import EpisodeFigures, Policy, episode_figures, fly_batch, fly_episode
from sim.tasks import ROBUST_TASKS, make_task

PolicyLoader = Callable[[str], Policy]
SMOOTHNESS_TOLERANCE = 0.2  # the policy may be up to 20 % rougher than the baseline
_CHUNK_EPISODES = 10  # seeds per chunk, whatever the workers: the same batches, the same bits


@dataclass(frozen=True)
class Scenario:
    """One scenario of the suite: a task preset with nested overrides (see
    :func:`sim.tasks.make_task`), e.g. ``{"episode_s": 20.0}`` for a short test flight."""

    name: str
    description: str
    task: str
    overrides: Mapping[str, Any] = field(default_factory=dict)

    def make_env(self) -> C172Env:
        """A c172p env flying this scenario's task."""
        return C172Env(self.task, **self.overrides)


NOMINAL_SCENARIOS: dict[str, Scenario] = {
    "S1": Scenario("S1", "seed task: 164 deg / 6000 ft from random offsets, calm air", "hold"),
    "S2": Scenario("S2", "8 target steps in 10 minutes, calm air", "steps"),
    "S3": Scenario("S3", "S2 in moderate turbulence, 15 kt wind", "steps-turbulent"),
}
# The robustness suite: S1 with one off-nominal factor each (sim.tasks.ROBUST_TASKS cites the
# source of every strength), and larger, faster target changes than S2's.
_ROBUST_DESCRIPTIONS = {
    "turbulence-severe": "S1 in severe Milspec turbulence (1e-5), 25 kt wind",
    "turbulence-extreme": "S1 in extreme Milspec turbulence (1e-6), 30 kt wind",
    "microburst": "S1 through a microburst: 30 kt head-to-tail, 720 fpm down",
    "elevator-40": "S1 with the elevator at 40 % effectiveness",
    "aileron-50": "S1 with the ailerons at 50 % effectiveness",
    "heavy": "S1 at 2,256 lb (+20 %), CG as loaded",
    "cg-forward": "S1 at 2,400 lb, CG at the forward limit (38.5 in)",
    "cg-aft": "S1 at 2,400 lb, CG at the aft limit (47.3 in)",
    "power-70": "S1 with 70 % of full-throttle power",
    "sensors": "S1 with sensor noise and 0.2 s of delay",
    "targets-unseen": "12 target steps of 45-180 deg / 1,000-2,500 ft in 10 minutes",
}
ROBUST_SCENARIOS: dict[str, Scenario] = {
    name: Scenario(name, _ROBUST_DESCRIPTIONS[name], f"robust-{name}") for name in ROBUST_TASKS
}
SCENARIOS: dict[str, Scenario] = {**NOMINAL_SCENARIOS, **ROBUST_SCENARIOS}
SUITES: dict[str, tuple[str, ...]] = {
    "nominal": tuple(NOMINAL_SCENARIOS),
    "robust": tuple(ROBUST_SCENARIOS),
}
# Where the robustness goal asks the policy for RMS errors this far below the PID's.
ROBUST_MARGIN_SCENARIOS = ("turbulence-severe", "turbulence-extreme", "elevator-40", "aileron-50")
ROBUST_MARGIN = 0.2


@dataclass(frozen=True)
class PolicySpec:
    """How a worker gets a policy: ``kind="pid"`` for the PID baseline, or ``kind="file"`` with
    the ``path`` of a learned policy, loaded by the ``loader`` given to the evaluation."""

    kind: Literal["pid", "file"] = "pid"
    path: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("pid", "file"):
            raise ValueError(f"PolicySpec.kind must be 'pid' or 'file', got {self.kind!r}")
        if (self.kind == "file") != bool(self.path):
            raise ValueError(f"a 'file' spec needs a path and a 'pid' spec none, got {self}")


PID_BASELINE = PolicySpec("pid")


@dataclass(frozen=True)
class Figures:
    """A scenario's aggregate figures over its episodes (see the module docstring)."""

    episodes: int
    crashes: int
    in_band_pct: float
    heading_5deg_pct: float
    altitude_rms_ft: float
    heading_rms_deg: float
    responses: int
    settled_pct: float | None
    settle_median_s: float | None
    settle_p90_s: float | None
    settle_mean_s: float | None
    altitude_overshoot_ft: float | None
    heading_overshoot_deg: float | None
    max_bank_max_deg: float
    max_bank_mean_deg: float
    smoothness: float
    held_pct: float | None


@dataclass(frozen=True)
class ScenarioResult:
    """One policy's episodes in one scenario, in seed order, and their aggregate."""

    scenario: str
    episodes: tuple[EpisodeFigures, ...]

    @property
    def seeds(self) -> list[int]:
        return [e.seed for e in self.episodes]

    @cached_property
    def figures(self) -> Figures:
        return aggregate(self.episodes)

    def to_json(self) -> dict[str, Any]:
        """The aggregate figures and every episode's figures, as plain JSON values."""
        return {
            "figures": dataclasses.asdict(self.figures),
            "episodes": [dataclasses.asdict(e) for e in self.episodes],
        }


@dataclass(frozen=True)
class SuiteResult:
    """Every policy in every scenario over the same seeds: ``results[scenario][policy]``."""

    seeds: tuple[int, ...]
    scenarios: tuple[Scenario, ...]
    policies: dict[str, PolicySpec]
    results: dict[str, dict[str, ScenarioResult]]

    def to_json(self) -> dict[str, Any]:
        """Seeds, policies and, per scenario and policy, every figure and episode outcome."""
        return {
            "seeds": list(self.seeds),
            "policies": {name: dataclasses.asdict(s) for name, s in self.policies.items()},
            "scenarios": {
                s.name: {
                    "description": s.description,
                    "task": s.task,
                    "overrides": dict(s.overrides),
                    "policies": {
                        name: result.to_json() for name, result in self.results[s.name].items()
                    },
                }
                for s in self.scenarios
            },
        }


# -- figures --------------------------------------------------------------------------------


def aggregate(episodes: Sequence[EpisodeFigures]) -> Figures:
    """A scenario's aggregate figures over its episodes (see the module docstring)."""
    steps = np.array([e.steps for e in episodes], dtype=np.float64)
    responses = [r for e in episodes for r in e.responses]
    settle = [r.settle_s for r in responses if r.settle_s is not None]
    max_bank = [e.max_bank_deg for e in episodes]
    return Figures(
        episodes=len(episodes),
        crashes=sum(e.crashed for e in episodes),
        in_band_pct=_mean([e.in_band_pct for e in episodes]),
        heading_5deg_pct=_mean([e.heading_5deg_pct for e in episodes]),
        altitude_rms_ft=_pooled_rms([e.altitude_rms_ft for e in episodes], steps),
        heading_rms_deg=_pooled_rms([e.heading_rms_deg for e in episodes], steps),
        responses=len(responses),
        settled_pct=100.0 * len(settle) / len(responses) if responses else None,
        settle_median_s=_percentile(settle, 50.0),
        settle_p90_s=_percentile(settle, 90.0),
        settle_mean_s=_mean_or_none(settle),
        altitude_overshoot_ft=_mean_or_none([r.altitude_overshoot_ft for r in responses]),
        heading_overshoot_deg=_mean_or_none([r.heading_overshoot_deg for r in responses]),
        max_bank_max_deg=float(np.max(max_bank)),
        max_bank_mean_deg=_mean(max_bank),
        smoothness=_mean([e.smoothness for e in episodes]),
        held_pct=_mean_or_none([100.0 * e.held for e in episodes if e.held is not None]),
    )


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values))


def _mean_or_none(values: Sequence[float]) -> float | None:
    return _mean(values) if values else None


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _pooled_rms(rms: Sequence[float], steps: np.ndarray) -> float:
    """The RMS over all steps of all episodes, from each episode's RMS and step count."""
    return float(np.sqrt(np.sum(np.square(rms) * steps) / np.sum(steps)))


def acceptance(result: SuiteResult, policy: str, baseline: str = "pid") -> dict[str, bool]:
    """The bar for ``policy`` against ``baseline``, per scenario flown.

    Everywhere: no crashes. Nominal: in the target-step scenarios (S2, S3) RMS altitude and
    heading errors no worse than the baseline's, and smoothness within
    :data:`SMOOTHNESS_TOLERANCE` of the baseline's or better. Robust: where the baseline
    crashes or fails to hold (``held_pct`` below 100), the policy holds every episode; RMS
    errors :data:`ROBUST_MARGIN` below the baseline's in :data:`ROBUST_MARGIN_SCENARIOS`, and
    no worse in the others."""
    checks: dict[str, bool] = {}
    for scenario in result.scenarios:
        name = scenario.name
        ours = result.results[name][policy].figures
        theirs = result.results[name][baseline].figures
        checks[f"{name} no crashes"] = ours.crashes == 0
        if name in NOMINAL_SCENARIOS:
            if name != "S1":
                checks[f"{name} altitude RMS"] = ours.altitude_rms_ft <= theirs.altitude_rms_ft
                checks[f"{name} heading RMS"] = ours.heading_rms_deg <= theirs.heading_rms_deg
            checks[f"{name} smoothness"] = ours.smoothness <= theirs.smoothness * (
                1.0 + SMOOTHNESS_TOLERANCE
            )
            continue
        # Holding is defined for tasks without target steps; elsewhere "no crashes" stands.
        if theirs.held_pct is not None and (theirs.crashes or theirs.held_pct < 100.0):
            checks[f"{name} holds where {baseline} does not"] = ours.held_pct == 100.0
        factor = 1.0 - ROBUST_MARGIN if name in ROBUST_MARGIN_SCENARIOS else 1.0
        checks[f"{name} altitude RMS"] = ours.altitude_rms_ft <= factor * theirs.altitude_rms_ft
        checks[f"{name} heading RMS"] = ours.heading_rms_deg <= factor * theirs.heading_rms_deg
    return checks


# -- flying ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Chunk:
    """Contiguous seeds of one policy in one scenario, flown by one worker call."""

    policy: str
    spec: PolicySpec
    scenario: Scenario
    seeds: tuple[int, ...]
    loader: PolicyLoader | None
    router: str | None = None


def load(spec: PolicySpec, agent_hz: float, loader: PolicyLoader | None = None) -> Policy:
    """The policy ``spec`` names: the PID baseline at ``agent_hz``, or ``loader(spec.path)``."""
    _check_loadable(spec, loader)
    return PIDAutopilot(agent_hz=agent_hz) if spec.kind == "pid" else loader(spec.path)


def _check_loadable(spec: PolicySpec, loader: PolicyLoader | None) -> None:
    if spec.kind == "file" and loader is None:
        raise ValueError(f"{spec} needs a loader, e.g. loader=agent.load_policy")


def _fly_chunk(chunk: _Chunk) -> list[EpisodeFigures]:
    """Fly a chunk's episodes (the worker's job) and return their figures in seed order."""
    task = make_task(chunk.scenario.task, **chunk.scenario.overrides)
    policy = load(chunk.spec, task.agent_hz, chunk.loader)
    batched = bool(getattr(policy, "batched", False))
    options = dict(chunk.scenario.overrides) or None
    with ExitStack() as stack:
        envs = _chunk_envs(chunk, len(chunk.seeds) if batched else 1, stack)
        if batched:
            logs = fly_batch(envs, policy, chunk.seeds, task.agent_hz, options)
        else:
            logs = [fly_episode(envs[0], policy, s, task.agent_hz, options) for s in chunk.seeds]
    from_start = task.target_steps.count == 0
    return [episode_figures(log, s, from_start) for log, s in zip(logs, chunk.seeds, strict=True)]


def _chunk_envs(chunk: _Chunk, count: int, stack: ExitStack) -> list[gym.Env]:
    """``count`` envs flying the chunk's scenario: local ones, or with a ``router``, the
    instances of a bridge hosted here and flown through the bus (so that a recorder on that
    bus sees every evaluation flight), whose resets then apply the scenario's overrides."""
    if chunk.router is None:
        envs = [chunk.scenario.make_env() for _ in range(count)]
    else:
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", f"eval-{chunk.scenario.name}-{chunk.policy}")
        name = f"{name[:50]}-{chunk.seeds[0]}"
        sim = f"c172:{chunk.scenario.task}"
        stack.enter_context(hosted_bridge(sim, count, chunk.router, name, DEFAULT_PREFIX))
        session = open_session(connect=[chunk.router])
        stack.callback(session.close)
        envs = [RemoteEnv("c172", name, i, session=session) for i in range(count)]
    for env in envs:
        stack.callback(env.close)
    return envs


def _chunks(
    specs: Mapping[str, PolicySpec],
    scenarios: Iterable[Scenario],
    seeds: Sequence[int],
    workers: int,
    loader: PolicyLoader | None,
    router: str | None = None,
) -> list[_Chunk]:
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not seeds:
        raise ValueError("evaluation needs at least one seed")
    for spec in specs.values():
        _check_loadable(spec, loader)
    parts = math.ceil(len(seeds) / _CHUNK_EPISODES)
    return [
        _Chunk(name, spec, scenario, tuple(int(s) for s in part), loader, router)
        for scenario in scenarios
        for name, spec in specs.items()
        for part in np.array_split(np.asarray(seeds), parts)
    ]


def _fly_all(
    chunks: Sequence[_Chunk], workers: int, progress: bool
) -> dict[tuple[str, str], list[EpisodeFigures]]:
    """Every chunk's figures, joined in seed order per (scenario, policy)."""
    results: dict[tuple[str, str], list[EpisodeFigures]] = {}
    with ExitStack() as stack:
        advance = stack.enter_context(_progress_bar(progress, sum(len(c.seeds) for c in chunks)))
        mapper = (
            map
            if workers == 1
            else stack.enter_context(
                ProcessPoolExecutor(
                    workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    # the PID alone needs no torch, so a PID-only pool imports none
                    initializer=_single_threaded
                    if any(c.spec.kind == "file" for c in chunks)
                    else None,
                )
            ).map
        )
        for chunk, figures in zip(chunks, mapper(_fly_chunk, chunks), strict=True):
            results.setdefault((chunk.scenario.name, chunk.policy), []).extend(figures)
            advance(len(chunk.seeds))
    return results


def _single_threaded() -> None:
    """A worker's torch runs on one thread: the workers already fill the cores, and more
    threads per worker only spin against each other (small networks, batches of 10)."""
    import torch  # here: only the workers of a pool that flies policy files need it

    torch.set_num_threads(1)


@contextmanager
def _progress_bar(enabled: bool, total: int) -> Iterator[Callable[[int], None]]:
    """An ``advance(episodes)`` callable driving a rich bar (a no-op when not ``enabled``)."""
    with Progress(disable=not enabled, transient=True) as bar:
        task = bar.add_task("evaluating episodes", total=total)
        yield lambda episodes: bar.advance(task, episodes)


def evaluate(
    policy_spec: PolicySpec,
    scenario: Scenario,
    seeds: Sequence[int],
    workers: int = 2,
    loader: PolicyLoader | None = None,
    progress: bool = False,
    router: str | None = None,
) -> ScenarioResult:
    """Fly ``policy_spec`` in ``scenario`` once per seed.

    Args:
        policy_spec: the policy, loaded in each worker (see :func:`load`).
        scenario: what to fly, e.g. ``SCENARIOS["S2"]``.
        seeds: one episode per seed, reported in this order.
        workers: processes to fly in; 1 flies in this process.
        loader: ``path -> policy`` for ``"file"`` specs, e.g. ``agent.load_policy``; it must
            pickle (a module-level function) when ``workers > 1``.
        progress: show a rich progress bar.
        router: fly through the bus of the router at this endpoint instead of in local envs:
            each chunk hosts a bridge of its own (named ``eval-<scenario>-<policy>-<seed>``)
            and flies its instances, so a recorder on that bus records every flight. The
            figures are the same either way.
    """
    chunks = _chunks({"policy": policy_spec}, [scenario], seeds, workers, loader, router)
    return ScenarioResult(
        scenario.name, tuple(_fly_all(chunks, workers, progress)[(scenario.name, "policy")])
    )


def evaluate_suite(
    policy_specs: Mapping[str, PolicySpec],
    scenarios: Iterable[Scenario] = tuple(NOMINAL_SCENARIOS.values()),
    episodes: int = 100,
    first_seed: int = 0,
    workers: int = 2,
    loader: PolicyLoader | None = None,
    progress: bool = False,
    router: str | None = None,
) -> SuiteResult:
    """Fly every policy in every scenario over seeds ``first_seed .. first_seed + episodes - 1``.

    Args:
        policy_specs: name -> policy, in table order, e.g. ``{"policy": ..., "pid": PID_BASELINE}``.
        scenarios: the scenarios, in table order (default: the nominal S1, S2, S3).
        episodes: episodes per policy and scenario.
        first_seed: the first episode's seed.
        workers, loader, progress, router: as for :func:`evaluate`; one pool serves the whole
            suite.
    """
    scenarios = tuple(scenarios)
    seeds = tuple(range(first_seed, first_seed + episodes))
    chunks = _chunks(policy_specs, scenarios, seeds, workers, loader, router)
    flown = _fly_all(chunks, workers, progress)
    return SuiteResult(
        seeds=seeds,
        scenarios=scenarios,
        policies=dict(policy_specs),
        results={
            s.name: {
                name: ScenarioResult(s.name, tuple(flown[s.name, name])) for name in policy_specs
            }
            for s in scenarios
        },
    )


# -- the table ------------------------------------------------------------------------------

# (header, Figures field, format) in column order.
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("crashes", "crashes", "d"),
    ("in band %", "in_band_pct", ".1f"),
    ("±5° %", "heading_5deg_pct", ".1f"),
    ("alt RMS ft", "altitude_rms_ft", ".1f"),
    ("hdg RMS °", "heading_rms_deg", ".2f"),
    ("settled %", "settled_pct", ".0f"),
    ("settle med s", "settle_median_s", ".1f"),
    ("settle p90 s", "settle_p90_s", ".1f"),
    ("overshoot ft", "altitude_overshoot_ft", ".1f"),
    ("overshoot °", "heading_overshoot_deg", ".1f"),
    ("bank max °", "max_bank_max_deg", ".1f"),
    ("bank mean °", "max_bank_mean_deg", ".1f"),
    ("mean |Δu|", "smoothness", ".4f"),
    ("held %", "held_pct", ".0f"),
)


def render_tables(result: SuiteResult, scenarios_per_table: int = 3) -> list[Table]:
    """Tables of ``scenarios_per_table`` scenarios each: a row per figure, a column per
    scenario and policy (policies side by side within each scenario), narrow enough for an
    80-column terminal with two policies."""
    seeds = result.seeds
    title = f"{len(seeds)} episodes per scenario, seeds {seeds[0]}..{seeds[-1]}"
    scenarios = result.scenarios
    return [
        _table(result, scenarios[start : start + scenarios_per_table], title)
        for start in range(0, len(scenarios), scenarios_per_table)
    ]


def _table(result: SuiteResult, scenarios: Sequence[Scenario], title: str) -> Table:
    table = Table(title=title)
    table.add_column("figure")
    columns = [
        (scenario.name, name, scenario_result.figures)
        for scenario in scenarios
        for name, scenario_result in result.results[scenario.name].items()
    ]
    for scenario, name, _ in columns:
        table.add_column(f"{scenario}\n{name}", justify="right")
    for header, key, fmt in _COLUMNS:
        table.add_row(header, *(_format(getattr(figures, key), fmt) for _, _, figures in columns))
    return table


def _format(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)
