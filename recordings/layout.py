"""A Foxglove layout that opens a flight, built with the SDK's own layout types
(``foxglove.layouts``): the Map and 3D panels on the aircraft, altitude and heading against
their targets, the four controls, the event log, and a tab of training metrics.

It names the topics a recording and the live server (:mod:`recordings.live`) carry: the bus
keys of one aircraft (``<prefix>/<sim>/<bridge>/state``, filtered to its instance) and of one
agent's metrics, and the derived Foxglove channels (:mod:`recordings.foxglove`). ``skybridge
foxglove --layout PATH`` writes it for any bridge and agent; ``docs/foxglove-layout.json`` is
the one for ``skybridge up`` and its recording (bridge ``embedded``, agent ``mission``) with a
training run's metrics (agent ``trainer``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import foxglove.layouts as fl

from bridge.protocol import DEFAULT_PREFIX, AgentKeys, Keys

CONTROLS = ("aileron_cmd_norm", "elevator_cmd_norm", "rudder_cmd_norm", "throttle")
TRAINING_FIGURES = ("mean_return", "in_band_pct", "steps_per_s")


@dataclass(frozen=True)
class FlightView:
    """Which aircraft and which agents a layout shows."""

    sim: str = "c172"
    bridge: str = "embedded"
    instance: int = 0
    trainer: str = "trainer"  # the agent whose training metrics it plots
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if self.instance < 0:
            raise ValueError(f"the instance must be >= 0, got {self.instance}")
        Keys(self.sim, self.bridge, self.prefix)  # refuses a bad name or prefix
        AgentKeys(self.trainer, self.prefix)

    @property
    def frame(self) -> str:
        return f"{self.sim}/{self.bridge}/{self.instance}"

    @property
    def state_topic(self) -> str:
        return Keys(self.sim, self.bridge, self.prefix).verb("state")

    def telemetry(self, field: str) -> str:
        """The message path of one telemetry field of this aircraft's ``State``."""
        return f"{self.state_topic}.states[:]{{instance=={self.instance}}}.telemetry.{field}"

    @property
    def metrics_topic(self) -> str:
        return AgentKeys(self.trainer, self.prefix).metrics


def plot(title: str, view: FlightView, fields: tuple[str, ...]) -> fl.PlotPanel:
    series = [fl.PlotSeries(value=view.telemetry(field), label=field) for field in fields]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True))


def flight_layout(view: FlightView | None = None) -> fl.Layout:
    """The layout for ``view``'s aircraft (default: ``skybridge up``'s)."""
    view = view or FlightView()
    location = f"foxglove/{view.frame}/location"
    charts = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=plot("altitude", view, ("altitude_ft", "target_altitude_ft"))),
            fl.SplitItem(content=plot("heading", view, ("heading_true_deg", "target_heading_deg"))),
            fl.SplitItem(content=plot("controls", view, CONTROLS)),
        ],
    )
    views = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=fl.MapPanel(config=fl.MapConfig(follow_topic=location))),
            fl.SplitItem(content=fl.ThreeDeePanel(config=fl.ThreeDeeConfig(follow_tf=view.frame))),
            fl.SplitItem(
                proportion=0.6,
                content=fl.LogPanel(config=fl.LogConfig(topic_to_render="foxglove/log")),
            ),
        ],
    )
    training = fl.PlotPanel(
        title=f"training: {view.trainer}",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{view.metrics_topic}.{name}", label=name)
                for name in TRAINING_FIGURES
            ],
            show_legend=True,
        ),
    )
    flight = fl.SplitContainer(
        direction="row",
        items=[fl.SplitItem(content=views), fl.SplitItem(proportion=1.2, content=charts)],
    )
    return fl.Layout(
        content=fl.TabContainer(
            tabs=[
                fl.TabItem(title=f"flight {view.frame}", content=flight),
                fl.TabItem(title="training", content=training),
            ]
        )
    )


def layout_json(layout: fl.Layout) -> str:
    """The layout as the file Foxglove imports (indented, so that a change reads as a diff)."""
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
