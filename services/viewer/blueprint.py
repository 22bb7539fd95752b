"""The viewer's layout: wrench, gripper and position plots over one lane per stage (named in words), beside
the 3-D cell, the stages as text and the task graph, so a person sees at a glance what the robot feels, what
the segmenter guessed live, what it settled on, what the store asked and what the robot executed."""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr
import rerun.blueprint as rrb

from services.viewer import core

#: every time axis shows the whole recording (plots and lanes line up under the time cursor); linked to the
#: global axis instead, a browser that loads a recording bit by bit keeps the range of its first bits
_WHOLE = rrb.TimeAxis(link=rrb.components.LinkAxis.Independent,
                      view_range=rr.TimeRange(start=rr.TimeRangeBoundary.infinite(),
                                              end=rr.TimeRangeBoundary.infinite()))
#: the stages every session has: shown from the start (the others once they hold data: each new layout
#: is some 45 more chunks for a browser to load)
CORE_LANES = ("live", "settled", "questions", "executed")


def _plot(name: str, *paths: str, y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths), axis_x=_WHOLE,
                              axis_y=rrb.ScalarAxis(range=y_range) if y_range else None,
                              plot_legend=rrb.PlotLegend(corner="LeftTop"))


def lanes_shown(lanes: Sequence[str] = ()) -> list[str]:
    """The lanes laid out: the core stages and `lanes` (those that hold data), in `core.LANES` order."""
    unknown = set(lanes) - set(core.LANES)
    if unknown:
        raise ValueError(f"unknown lane(s) {', '.join(sorted(unknown))}; expected some of: {', '.join(core.LANES)}")
    return [name for name in core.LANES if name in lanes or name in CORE_LANES]


def lane_view(lane: str) -> rrb.StateTimelineView:
    spec = core.LANES[lane]
    return rrb.StateTimelineView(name=spec.title, origin=spec.path, contents=[spec.path], time_view=_WHOLE)


def blueprint(lanes: Sequence[str] = ()) -> rrb.Blueprint:
    """The default layout of the InTAP viewer, with a lane for each of `lanes_shown(lanes)`: the plots, the
    cell and the stages as text on top, the lanes across the whole width below (the more pixels a second of
    robot time has, the more skill names fit in their boxes)."""
    shown = lanes_shown(lanes)
    signals = rrb.Vertical(
        rrb.Horizontal(
            _plot("Force [N] (pale: raw, dark: tool weight removed)", core.FORCE),
            _plot("Torque [Nm] (pale: raw, dark: tool weight removed)", core.TORQUE),
        ),
        rrb.Horizontal(
            _plot("Gripper width (1: open)", core.GRIPPER_WIDTH, y_range=(-0.05, 1.05)),
            _plot("Position [m]", core.POSITION),
        ),
        row_shares=[3, 2],
    )
    text = rrb.Tabs(
        rrb.TextDocumentView(name="Stages at a glance", origin=core.STAGES),
        rrb.GraphView(name="Task graph", origin="graph", contents=[core.GRAPH_NODES]),
        rrb.TextDocumentView(name="Skills", origin="graph", contents=[core.GRAPH_TABLE]),
        rrb.TextLogView(name="Events", origin=core.EVENTS),
        active_tab=0,
    )
    # looking at the work area of the cell (base frame, metres) from the front right, a little above
    cell = rrb.Spatial3DView(name="Cell: tool-centre path by skill", origin=core.CELL,
                             eye_controls=rrb.EyeControls3D(position=[1.1, -0.9, 0.75], look_target=[0.4, 0.0, 0.15],
                                                            eye_up=[0.0, 0.0, 1.0]))
    top = rrb.Horizontal(signals, cell, text, column_shares=[5, 2, 2.5])
    return rrb.Blueprint(
        rrb.Vertical(top, rrb.Vertical(*(lane_view(lane) for lane in shown)), row_shares=[5, 1.0 * len(shown)]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # the cursor stays at the newest data: the text views show the latest state, live and loaded
        rrb.TimePanel(timeline=core.TIMELINE, state="collapsed", play_state="following"),
    )
