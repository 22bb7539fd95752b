"""The viewer's layout: wrench, gripper and position plots over the stacked skill lanes, beside the 3-D cell
and the task graph, so a person sees at a glance what the robot feels and how the system segments it."""

from __future__ import annotations

import rerun.blueprint as rrb

from services.viewer import core

#: every time axis follows the global one, so plots and lanes line up under the time cursor
_LINKED = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)


def _plot(name: str, *paths: str, y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths), axis_x=_LINKED,
                              axis_y=rrb.ScalarAxis(range=y_range) if y_range else None,
                              plot_legend=rrb.PlotLegend(corner="LeftTop"))


def blueprint() -> rrb.Blueprint:
    """The default layout of the InTAP viewer."""
    signals = rrb.Vertical(
        rrb.Horizontal(
            _plot("Force [N] (pale: raw)", core.FORCE_RAW, core.FORCE_COMP),
            _plot("Torque [Nm] (pale: raw)", core.TORQUE_RAW, core.TORQUE_COMP),
        ),
        rrb.Horizontal(
            _plot("Gripper width (1: open)", core.GRIPPER_WIDTH, y_range=(-0.05, 1.05)),
            _plot("Position [m]", core.POSITION),
        ),
        rrb.StateTimelineView(name="Skills: segmentation stages, truth, execution, gripper", origin="lanes",
                              time_view=_LINKED),
        row_shares=[3, 2, 3],
    )
    side = rrb.Vertical(
        rrb.Spatial3DView(name="Cell: tool-centre path by skill", origin=core.CELL),
        rrb.Tabs(
            rrb.GraphView(name="Task graph", origin="graph", contents=[core.GRAPH_NODES]),
            rrb.TextDocumentView(name="Skills", origin="graph", contents=[core.GRAPH_TABLE]),
            rrb.TextLogView(name="Events", origin=core.EVENTS),
        ),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(signals, side, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=core.TIMELINE, state="collapsed"),
    )
