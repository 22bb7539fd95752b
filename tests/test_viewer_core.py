"""The viewer's logging core: demonstrations written to an .rrd and read back with Rerun's reader."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from services.viewer import core
from shared import keys
from shared.recording import Recording
from shared.skills import COLOURS, STATUS_COLOURS


class Rrd:
    """The temporal rows of an .rrd per entity, and the static ones, as plain Python values."""

    def __init__(self, path: Path) -> None:
        self.rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.static: dict[str, dict[str, Any]] = defaultdict(dict)
        for chunk in RrdReader(path).stream().to_chunks():
            rb = chunk.to_record_batch()
            cols = {n: rb.column(n) for n in rb.schema.names}
            if core.TIMELINE in cols:
                cols[core.TIMELINE] = cols[core.TIMELINE].cast(pa.int64())
            data = {n: c.to_pylist() for n, c in cols.items()}
            for i in range(rb.num_rows):
                row = {n: v[i] for n, v in data.items()}
                if chunk.is_static:
                    self.static[chunk.entity_path].update({k: v for k, v in row.items() if v is not None})
                else:
                    self.rows[chunk.entity_path].append(row)
        for rows in self.rows.values():
            rows.sort(key=lambda r: (r.get(core.TIMELINE) or 0, r["rerun.controls.RowId"]))

    def column(self, entity: str, component: str) -> tuple[np.ndarray, list[Any]]:
        rows = [r for r in self.rows["/" + entity] if r.get(component) is not None]
        return np.array([r[core.TIMELINE] for r in rows]) / 1e9, [r[component] for r in rows]

    def states(self, entity: str) -> list[tuple[float, str]]:
        """The lane as the viewer reads it: the latest state logged at each time, repeats dropped."""
        t, states = self.column(entity, "StateChange:state")
        latest: dict[float, str] = {}
        for ti, s in zip(t.tolist(), states, strict=True):
            latest[round(ti, 6)] = s[0]
        out: list[tuple[float, str]] = []
        for ti in sorted(latest):
            if not out or out[-1][1] != latest[ti]:
                out.append((ti, latest[ti]))
        return out


def save(tmp_path: Path, log, name: str = "v.rrd") -> Rrd:
    rec = rr.RecordingStream("intap_test", recording_id=name)
    rec.save(tmp_path / name)
    log(rec)
    rec.flush()
    rec.disconnect()
    return Rrd(tmp_path / name)


def rgba(colour: tuple[int, int, int]) -> int:
    """A colour as Rerun stores it (0xRRGGBBAA)."""
    return int.from_bytes(bytes([*colour, 255]), "big")


def replay(recording: Recording):
    return lambda rec: core.log_recording(rec, recording, compensate=core.tool_weight_compensation)


def synthetic(duration: float = 4.0, mass: float = 0.5) -> Recording:
    """4 s at 500 Hz: identity orientation, a 10 N push from 1 s to 2 s, a grasp at 3 s."""
    t = np.round(np.arange(0.0, duration, 0.002), 6)
    ft = np.zeros((len(t), 6))
    ft[:, 2] = -9.81 * mass - np.where((t >= 1.0) & (t < 2.0), 10.0, 0.0)
    pos = np.stack([0.4 + 0.05 * t, np.zeros_like(t), 0.3 - 0.01 * t], axis=1)
    pose = np.hstack([pos, np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))])
    gt = np.round(np.arange(0.0, duration, 0.01), 6)
    grip = np.stack([np.where(gt < 3.0, 1.0, 0.3), np.where(gt < 3.0, -1, 1)], axis=1)
    truth = [{"label": label, "t_start": a, "t_end": b}
             for label, a, b in (("move", 0, 1), ("press", 1, 2), ("move", 2, 3), ("pick", 3, 3.9))]
    tool = {"name": "gripper", "mass": mass, "com": [0, 0, 0.05]}
    return Recording(t, ft, t, pose, gt, grip, tools=[(0.0, tool)],
                     truth=truth, states=[(0.0, {"t": 0.0, "recording": True, "demo_id": "d1"}),
                                          (3.95, {"t": 3.95, "recording": False, "demo_id": "d1"})])


def test_replayed_demonstration_logs_every_stream_on_robot_time(tmp_path):
    recording = synthetic()
    rrd = save(tmp_path, replay(recording))
    n = len(recording.ft_t)
    for entity in (core.FORCE_RAW, core.TORQUE_RAW, core.FORCE_COMP, core.TORQUE_COMP, core.POSITION):
        t, values = rrd.column(entity, "Scalars:scalars")
        assert len(t) == n, entity
        np.testing.assert_allclose(t, recording.ft_t, atol=1e-9)
        assert len(values[0]) == 3
    t, raw = rrd.column(core.FORCE_RAW, "Scalars:scalars")
    np.testing.assert_allclose(np.array(raw)[:, 2], recording.ft[:, 2], atol=1e-4)
    t, width = rrd.column(core.GRIPPER_WIDTH, "Scalars:scalars")
    assert len(t) == len(recording.grip_t)
    assert rrd.states(core.GRIPPER_STATUS) == [(0.0, "-1"), (3.0, "1")]
    assert rrd.states(core.LANES["truth"]) == [(0.0, "move"), (1.0, "press"), (2.0, "move"), (3.0, "pick"),
                                                (3.9, "")]
    assert rrd.states(core.LANES["teaching"]) == [(0.0, "recording"), (3.95, "")]
    t, translation = rrd.column(core.TCP, "Transform3D:translation")
    assert len(t) == len(recording.pose_t)
    np.testing.assert_allclose(translation[-1][0], recording.pose[-1, :3], atol=1e-6)
    # the lanes carry the thesis's skill colours and display names
    config = rrd.static["/" + core.LANES["truth"]]
    values = config["StateConfiguration:values"]
    press = values.index("press")
    assert config["StateConfiguration:labels"][press] == "Press"
    assert config["StateConfiguration:colors"][press] == rgba(COLOURS["press"])
    # the path, coloured by the truth (the only segmentation there is), in the skill colours
    t, strips = rrd.column(core.PATH, "LineStrips3D:strips")
    _, colours = rrd.column(core.PATH, "LineStrips3D:colors")
    assert len(strips[-1]) == 4
    assert colours[-1][1] == rgba(COLOURS["press"])


def test_compensated_wrench_has_the_tool_weight_removed(tmp_path):
    recording = synthetic(mass=0.8)
    rrd = save(tmp_path, replay(recording))
    t, comp = rrd.column(core.FORCE_COMP, "Scalars:scalars")
    fz = np.array(comp)[:, 2]
    push = (t >= 1.0) & (t < 2.0)
    np.testing.assert_allclose(fz[~push], 0.0, atol=1e-4)
    np.testing.assert_allclose(fz[push], -10.0, atol=1e-4)


def test_wrench_that_comes_before_any_pose_is_compensated_too(tmp_path):
    """Zenoh keeps no order across keys: 0.2 s of wrench arrives and is flushed before the first pose. It
    waits for that pose and is compensated with it; without any pose the last flush logs the raw wrench."""
    tool = {"name": "g", "mass": 0.5, "com": [0.0, 0.0, 0.0]}

    def log(with_pose: bool):
        def run(rec):
            bridge = core.ViewerBridge(rec, compensate=core.tool_weight_compensation)
            bridge.handle(keys.ROBOT_TOOL, tool)
            for i in range(100):
                bridge.handle(keys.ROBOT_FT, {"t": i * 0.002, "f": [0.0, 0.0, -4.905], "tau": [0.0, 0.0, 0.0]})
            bridge.flush()  # (the service's tick)
            if with_pose:
                for i in range(50):
                    bridge.handle(keys.ROBOT_POSE, {"t": i * 0.004, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]})
            bridge.flush(final=True)
        return run

    rrd = save(tmp_path, log(True), "posed.rrd")
    t, comp = rrd.column(core.FORCE_COMP, "Scalars:scalars")
    assert len(t) == 100 and max(abs(f[2]) for f in comp) < 1e-4
    assert len(rrd.column(core.FORCE_RAW, "Scalars:scalars")[0]) == 100
    rrd = save(tmp_path, log(False), "unposed.rrd")
    assert len(rrd.column(core.FORCE_RAW, "Scalars:scalars")[0]) == 100
    assert "/" + core.FORCE_COMP not in rrd.rows


def test_without_a_compensation_function_only_the_raw_wrench_is_logged(tmp_path):
    rrd = save(tmp_path, lambda rec: core.log_recording(rec, synthetic()))
    assert "/" + core.FORCE_RAW in rrd.rows
    assert "/" + core.FORCE_COMP not in rrd.rows


def test_revised_segmentation_reads_as_its_newest_version(tmp_path):
    v1 = [{"label": "move", "t_start": 0.0, "t_end": 5.0}]
    v2 = [{"label": "move", "t_start": 0.0, "t_end": 3.0}, {"label": "press", "t_start": 3.0, "t_end": 6.0}]
    v3 = [{"label": "move", "t_start": 0.0, "t_end": 2.0}, {"label": "slide", "t_start": 2.0, "t_end": 4.0},
          {"label": "move", "t_start": 4.5, "t_end": 7.0}]

    def log(rec):
        state = core.LaneState()
        for version in (v1, v2, v3):
            core.log_lane(rec, "preliminary", version, state, "d1")
        # another demonstration's lane does not disturb this one's
        core.log_lane(rec, "preliminary", [{"label": "pick", "t_start": 10.0, "t_end": 11.0}], state, "d2")

    rrd = save(tmp_path, log)
    assert rrd.states(core.LANES["preliminary"]) == [
        (0.0, "move"), (2.0, "slide"), (4.0, ""), (4.5, "move"), (7.0, ""), (10.0, "pick"), (11.0, "")]


def test_offline_segmentations_one_lane_each(tmp_path):
    seg = {
        "semantic": [{"label": "move", "start": 0, "end": 1.0}, {"label": "contact", "start": 1.0, "end": 2}],
        "data-driven": [{"label": "press", "start": 0.9, "end": 2.1}],
        "combined": [{"label": "move", "start": 0, "end": 1.0}, {"label": "press", "start": 1.0, "end": 2}],
    }
    rrd = save(tmp_path, lambda rec: (core.log_setup(rec), core.log_segmentations(rec, seg)))
    assert rrd.states(core.LANES["semantic"]) == [(0.0, "move"), (1.0, "contact"), (2.0, "")]
    assert rrd.states(core.LANES["data-driven"]) == [(0.9, "press"), (2.1, "")]
    assert rrd.states(core.LANES["combined"]) == [(0.0, "move"), (1.0, "press"), (2.0, "")]


def test_bad_segmentations_are_refused_with_a_clear_message():
    rec = rr.RecordingStream("intap_test", recording_id="bad")
    rec.memory_recording()
    with pytest.raises(ValueError, match="unknown lane.*semantik"):
        core.log_segmentations(rec, {"semantik": []})
    with pytest.raises(ValueError, match="needs label and t_start"):
        core.log_segmentations(rec, {"semantic": [{"label": "move", "begin": 0.0}]})


def skill(i: int, label: str, a: float, b: float, status: str) -> dict[str, Any]:
    return {"index": i, "id": f"s{i}", "label": label, "t_start": a, "t_end": b, "status": status,
            "demo_id": "d1"}


def test_live_messages_lanes_graph_and_execution(tmp_path):
    recording = synthetic()

    def log(rec):
        bridge = core.ViewerBridge(rec)
        for key, _t, msg in recording.messages():
            bridge.handle(key, msg)
            if key == keys.ROBOT_FT and msg["t"] == 1.5:
                bridge.handle(keys.GRAPH_PRELIMINARY, {"demo_id": "d1", "rev": 1, "skills": [
                    skill(0, "move", 0.0, 1.1, "preliminary"), skill(1, "press", 1.1, 1.5, "predicting")]})
        bridge.handle(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": [
            skill(0, "move", 0.0, 1.0, "final"), skill(1, "press", 1.0, 2.0, "final"),
            skill(2, "move", 2.0, 3.0, "final"), skill(3, "pick", 3.0, 3.9, "final")],
            "warnings": ["t=0.000..0.500 s of the demonstration is missing: the segmenter was not running then"]})
        bridge.handle(keys.EXECUTOR_STATUS,
                      {"t": 5.0, "state": "running", "skill_index": 1, "label": "press"})
        bridge.handle(keys.EXECUTOR_STATUS, {"t": 6.0, "state": "done"})
        bridge.flush()
        with pytest.raises(ValueError, match="does not log key"):
            bridge.handle("robot/cmd", {})

    rrd = save(tmp_path, log)
    assert rrd.states(core.LANES["preliminary"]) == [(0.0, "move"), (1.1, "press"), (1.5, "")]
    assert rrd.states(core.LANES["final"])[:3] == [(0.0, "move"), (1.0, "press"), (2.0, "move")]
    assert rrd.states(core.LANES["executing"]) == [(5.0, "press"), (6.0, "")]
    t, colours = rrd.column(core.GRAPH_NODES, "GraphNodes:colors")
    red = rgba(STATUS_COLOURS["executing"])
    turquoise = rgba(STATUS_COLOURS["final"])
    assert colours[-2] == [turquoise, red, turquoise, turquoise]  # while skill 1 runs
    assert colours[-1] == [turquoise] * 4  # done
    _, edges = rrd.column(core.GRAPH_NODES, "GraphEdges:edges")
    assert edges[-1] == [{"first": "0", "second": "1"}, {"first": "1", "second": "2"},
                         {"first": "2", "second": "3"}]
    _, docs = rrd.column(core.GRAPH_TABLE, "TextDocument:text")
    assert "| 1 | 🟥 | Press | executing |" in docs[-2][0]
    _, texts = rrd.column(core.EVENTS, "TextLog:text")
    assert any("executing skill 1 (Press)" in x[0] for x in texts)
    assert ["d1: t=0.000..0.500 s of the demonstration is missing: the segmenter was not running then"] in texts
    # the path took the final graph's colours
    _, path_colours = rrd.column(core.PATH, "LineStrips3D:colors")
    assert path_colours[-1][-2:] == [rgba(COLOURS["pick"]),
                                     rgba(core.UNLABELLED)]  # after 3.9 s


def test_simulated_demonstration_replays(tmp_path):
    simulate = pytest.importorskip("services.sensor_sim.simulate")
    recording = simulate.simulate("stamping", 0)
    rrd = save(tmp_path, replay(recording))
    t, _ = rrd.column(core.FORCE_COMP, "Scalars:scalars")
    assert len(t) == len(recording.ft_t)
    truth = [s for s in rrd.states(core.LANES["truth"]) if s[1]]
    assert [s[1] for s in truth] == [s["label"] for s in recording.truth]
    assert "/cell/objects" in rrd.static or "/cell/fixtures" in rrd.static
