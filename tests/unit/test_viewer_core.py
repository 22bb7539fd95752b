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


def lane(name: str) -> str:
    return core.LANES[name].path


def test_replayed_demonstration_logs_every_stream_on_robot_time_at_display_rates(tmp_path):
    recording = synthetic()
    rrd = save(tmp_path, replay(recording))
    every = {"ft": 5, "pose": 10}  # 500 Hz sensor -> 100 Hz wrench, 50 Hz pose (DISPLAY_RATES)
    for entity, stream, width in ((core.FORCE, "ft", 6), (core.TORQUE, "ft", 6), (core.POSITION, "pose", 3)):
        t, values = rrd.column(entity, "Scalars:scalars")
        np.testing.assert_allclose(t, recording.ft_t[::every[stream]], atol=1e-9, err_msg=entity)
        assert len(values[0]) == width
    t, force = rrd.column(core.FORCE, "Scalars:scalars")
    np.testing.assert_allclose(np.array(force)[:, 5], recording.ft[::5, 2], atol=1e-4)  # raw fz
    # the gripper width where it changes (and at the end of each batch), not 100 times a second
    t, width = rrd.column(core.GRIPPER_WIDTH, "Scalars:scalars")
    assert 2 <= len(t) < 10 and {w[0] for w in width} == {1.0, 0.3}
    assert min(t[np.array([w[0] for w in width]) == 0.3]) == pytest.approx(3.0)
    assert rrd.states(lane("truth")) == [(0.0, "move"), (1.0, "press"), (2.0, "move"), (3.0, "pick"), (3.9, "")]
    t, translation = rrd.column(core.TCP, "Transform3D:translation")
    assert len(t) == len(recording.pose_t[::10])
    np.testing.assert_allclose(translation[-1][0], recording.pose[-10, :3], atol=1e-6)
    # the lanes carry the thesis's skill colours and display names
    config = rrd.static["/" + lane("truth")]
    values = config["StateConfiguration:values"]
    press = values.index("press")
    assert config["StateConfiguration:labels"][press] == "Press"
    assert config["StateConfiguration:colors"][press] == rgba(COLOURS["press"])
    # the path, coloured by the truth (the only segmentation there is), in the skill colours
    t, strips = rrd.column(core.PATH, "LineStrips3D:strips")
    _, colours = rrd.column(core.PATH, "LineStrips3D:colors")
    assert len(strips[-1]) == 4
    assert colours[-1][1] == rgba(COLOURS["press"])


def test_robot_streams_go_out_in_few_large_chunks(tmp_path):
    """A browser takes a while for each chunk: 4 s of 500 Hz streams, flushed after every message (as often as
    a live tick could), are about one chunk per second of robot time per entity (and one more at each tool
    announcement, start and stop, where what came before goes out first)."""
    rrd_path = tmp_path / "chunks.rrd"
    save(tmp_path, replay(synthetic()), "chunks.rrd")
    chunks = defaultdict(int)
    for chunk in RrdReader(rrd_path).stream().to_chunks():
        chunks[chunk.entity_path] += 1
    for entity in (core.FORCE, core.TORQUE, core.POSITION, core.TCP):
        assert 1 <= chunks["/" + entity] <= 4 + 3, (entity, chunks["/" + entity])


def test_decimation_keeps_a_sample_every_period_across_batches():
    t = np.round(np.arange(0.0, 1.0, 0.002), 6)
    first, nxt = core.decimate(t[:137], 100.0)
    second, _ = core.decimate(t[137:], 100.0, nxt)
    kept = np.concatenate([t[:137][first], t[137:][second]])
    np.testing.assert_allclose(kept, np.arange(0.0, 1.0, 0.01), atol=1e-9)
    assert len(core.decimate(np.empty(0), 100.0)[0]) == 0


def test_compensated_wrench_has_the_tool_weight_removed(tmp_path):
    recording = synthetic(mass=0.8)
    rrd = save(tmp_path, replay(recording))
    t, force = rrd.column(core.FORCE, "Scalars:scalars")
    fz = np.array(force)[:, 2]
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
    t, force = rrd.column(core.FORCE, "Scalars:scalars")
    assert len(t) == 20 and max(abs(f[2]) for f in force) < 1e-4  # 0.2 s at 100 Hz, all compensated
    assert all(f[5] == pytest.approx(-4.905) for f in force)  # the raw fz beside it
    rrd = save(tmp_path, log(False), "unposed.rrd")
    t, force = rrd.column(core.FORCE, "Scalars:scalars")
    assert len(t) == 20 and all(np.isnan(f[2]) and f[5] == pytest.approx(-4.905) for f in force)


def test_without_a_compensation_function_only_the_raw_wrench_is_logged(tmp_path):
    rrd = save(tmp_path, lambda rec: core.log_recording(rec, synthetic()))
    _, force = rrd.column(core.FORCE, "Scalars:scalars")
    assert all(np.isnan(f[:3]).all() and not np.isnan(f[3:]).any() for f in force)


def test_revised_segmentation_reads_as_its_newest_version(tmp_path):
    v1 = [{"label": "move", "t_start": 0.0, "t_end": 5.0}]
    v2 = [{"label": "move", "t_start": 0.0, "t_end": 3.0}, {"label": "press", "t_start": 3.0, "t_end": 6.0}]
    v3 = [{"label": "move", "t_start": 0.0, "t_end": 2.0}, {"label": "slide", "t_start": 2.0, "t_end": 4.0},
          {"label": "move", "t_start": 4.5, "t_end": 7.0}]

    def log(rec):
        state = core.LaneState()
        for version in (v1, v2, v3):
            core.log_lane(rec, "combined", version, state, "d1")
        # another demonstration's lane does not disturb this one's
        core.log_lane(rec, "combined", [{"label": "pick", "t_start": 10.0, "t_end": 11.0}], state, "d2")

    rrd = save(tmp_path, log)
    assert rrd.states(lane("combined")) == [
        (0.0, "move"), (2.0, "slide"), (4.0, ""), (4.5, "move"), (7.0, ""), (10.0, "pick"), (11.0, "")]


def test_offline_segmentations_one_lane_each(tmp_path):
    seg = {
        "semantic": [{"label": "move", "start": 0, "end": 1.0}, {"label": "contact", "start": 1.0, "end": 2}],
        "data-driven": [{"label": "press", "start": 0.9, "end": 2.1}],
        "combined": [{"label": "move", "start": 0, "end": 1.0}, {"label": "press", "start": 1.0, "end": 2}],
    }
    rrd = save(tmp_path, lambda rec: (core.log_setup(rec), core.log_segmentations(rec, seg)))
    assert rrd.states(lane("semantic")) == [(0.0, "move"), (1.0, "contact"), (2.0, "")]
    assert rrd.states(lane("data-driven")) == [(0.9, "press"), (2.1, "")]
    assert rrd.states(lane("combined")) == [(0.0, "move"), (1.0, "press"), (2.0, "")]
    assert rrd.static["/" + lane("semantic")]["StateConfiguration:labels"][0] == "Move"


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


def session(bridge: core.ViewerBridge, recording: Recording) -> None:
    """A taught and executed demonstration as the live cell publishes it: the robot streams, the segmenter's
    preliminary versions (the newest skill still guessed), the final graph, the store's question about the
    short Press and its answer (a merge), the stored graph after it, and the executor running it."""
    prelim = [(1.2, [skill(0, "move", 0.0, 1.05, "predicting")]),
              (1.3, [skill(0, "move", 0.0, 1.05, "preliminary"), skill(1, "contact", 1.05, 1.3, "predicting")]),
              (1.4, [skill(0, "move", 0.0, 1.05, "preliminary"), skill(1, "press", 1.05, 1.4, "predicting")]),
              (2.3, [skill(0, "move", 0.0, 1.05, "preliminary"), skill(1, "press", 1.05, 2.0, "preliminary"),
                     skill(2, "move", 2.0, 2.3, "predicting")])]
    for key, _t, msg in recording.messages():
        bridge.handle(key, msg)
        bridge.flush()
        for t_data, skills in prelim:
            if key == keys.ROBOT_FT and msg["t"] == t_data:
                bridge.handle(keys.GRAPH_PRELIMINARY, {"demo_id": "d1", "rev": 1, "skills": skills, "t_data": t_data})
    final = [skill(0, "move", 0.0, 1.0, "final"), skill(1, "press", 1.0, 2.0, "final"),
             skill(2, "move", 2.0, 2.8, "final"), skill(3, "press", 2.8, 3.0, "final"),
             skill(4, "pick", 3.0, 3.9, "final")]
    bridge.handle(keys.GRAPH_FINAL, {"demo_id": "d1", "skills": final,
                                     "warnings": ["t=0.000..0.500 s of the demonstration is missing"]})
    bridge.handle(keys.GRAPH_CURRENT, {"rev": 1, "skills": final})
    question = {"id": "q1", "kind": "merge", "skill_index": 3, "skill_id": "s3", "demo_id": "d1",
                "options": ["merge", "keep"], "scores": {}, "state": "open", "label": "press",
                "text": "Merge the short Press into Move?", "t_start": 2.8, "t_end": 3.0}
    bridge.handle(keys.GRAPH_QUESTIONS, question)
    bridge.handle(keys.GRAPH_QUESTIONS, {**question, "state": "answered", "choice": "merge", "skill_index": -1})
    merged = [*final[:2], skill(2, "move", 2.0, 3.0, "final"), skill(3, "pick", 3.0, 3.9, "final")]
    bridge.handle(keys.GRAPH_CURRENT, {"rev": 2, "skills": merged})
    for t, i, label in ((5.0, 0, "move"), (6.0, 1, "press")):
        bridge.handle(keys.EXECUTOR_STATUS, {"t": t, "state": "running", "skill_index": i, "label": label})
    bridge.handle(keys.EXECUTOR_STATUS, {"t": 7.0, "state": "done", "skill_index": 1, "label": "press"})
    bridge.flush(final=True)


def test_live_session_every_lane_shown_holds_its_stage(tmp_path):
    """Each lane the layout shows holds data, named in words, numbered from 1 where it shows stored skills:
    the live guess (when the segmenter made it), the settled skills (final, then as stored after the merge),
    the question with its answer, the skills executed; the stages read as text too."""
    shown: list[list[str]] = []

    def log(rec):
        bridge = core.ViewerBridge(rec, on_lanes=shown.append)
        session(bridge, synthetic())
        with pytest.raises(ValueError, match="does not log key"):
            bridge.handle("robot/cmd", {})

    rrd = save(tmp_path, log)
    assert shown[-1] == ["truth", "live", "settled", "questions", "executed"]
    # the live guess: the newest skill of each version, at the time the segmenter made it; ended at the stop
    assert rrd.states(lane("live")) == [(1.2, "move"), (1.3, "contact"), (1.4, "press"), (2.3, "move"),
                                        (3.95, "")]
    # settled: the final graph, then the stored one: the short Press (skill 4) merged into skill 3 Move
    assert rrd.states(lane("settled")) == [(0.0, "0:move"), (1.0, "1:press"), (2.0, "2:move"), (3.0, "3:pick"),
                                           (3.9, "")]
    config = rrd.static["/" + lane("settled")]
    assert dict(zip(config["StateConfiguration:values"], config["StateConfiguration:labels"], strict=True))[
        "3:pick"] == "4 Pick"
    # the question stays on its segment, labelled with the skill (from 1), the question and the answer
    assert rrd.states(lane("questions")) == [(2.8, "q1"), (3.0, "")]
    assert rrd.static["/" + lane("questions")]["StateConfiguration:labels"] == [
        "skill 4 Press ? Merge the short Press into Move? → merge"]
    assert rrd.states(lane("executed")) == [(5.0, "0:move"), (6.0, "1:press"), (7.0, "")]
    config = rrd.static["/" + lane("executed")]
    assert sorted(config["StateConfiguration:labels"]) == ["1 Move", "2 Press"]
    assert config["StateConfiguration:colors"][config["StateConfiguration:values"].index("1:press")] == \
        rgba(COLOURS["press"])
    _, docs = rrd.column(core.STAGES, "TextDocument:text")
    text = docs[-1][0]
    for line in ("Move › Press › Move › Pick",  # the truth
                 "Move › Contact › Press › Move",  # the live guesses
                 "1 Move › 2 Press › 3 Move › 4 Pick",  # as stored after the merge
                 "skill 4 Press ? Merge the short Press into Move? → merge",
                 "1 Move › 2 Press (done)"):
        assert line in text, (line, text)
    # the graph: numbered from 1, red while a skill runs; the table too
    _, labels = rrd.column(core.GRAPH_NODES, "GraphNodes:labels")
    assert labels[-1] == ["1 Move", "2 Press", "3 Move", "4 Pick"]
    _, colours = rrd.column(core.GRAPH_NODES, "GraphNodes:colors")
    red, turquoise = rgba(STATUS_COLOURS["executing"]), rgba(STATUS_COLOURS["final"])
    assert colours[-2] == [turquoise, red, turquoise, turquoise]  # while skill 2 runs
    assert colours[-1] == [turquoise] * 4  # done
    _, docs = rrd.column(core.GRAPH_TABLE, "TextDocument:text")
    assert "| 2 | 🟥 | Press | executing |" in docs[-2][0]
    _, texts = rrd.column(core.EVENTS, "TextLog:text")
    assert any("executing skill 2 Press" in x[0] for x in texts)
    assert ["d1: t=0.000..0.500 s of the demonstration is missing"] in texts
    # the path took the stored graph's colours
    _, path_colours = rrd.column(core.PATH, "LineStrips3D:colors")
    assert path_colours[-1][-2:] == [rgba(COLOURS["pick"]), rgba(core.UNLABELLED)]  # after 3.9 s


def test_the_layout_names_each_lane_in_words_and_shows_only_lanes_with_data(tmp_path):
    """The views of the lanes are titled in words, one per lane that holds data (and the core stages); every
    lane a session shows carries states that are not gaps (an empty lane would fail this)."""
    from services.viewer.blueprint import blueprint, lane_view, lanes_shown

    def log(rec):
        bridge = core.ViewerBridge(rec)
        session(bridge, synthetic())
        rec.send_blueprint(blueprint(bridge.lanes_with_data))
        log.lanes = lanes_shown(bridge.lanes_with_data)

    rrd = save(tmp_path, log)
    assert log.lanes == ["truth", "live", "settled", "questions", "executed"]
    for name in log.lanes:
        view = lane_view(name)
        title = core.LANES[name].title
        assert "/" not in title and "_" not in title and title[0].isupper(), title
        assert view.name == title
        assert any(state for _, state in rrd.states(core.LANES[name].path)), f"lane {name} holds no data"
    assert lanes_shown([]) == ["live", "settled", "questions", "executed"]
    assert lanes_shown(["combined"])[-1] == "combined"
    with pytest.raises(ValueError, match="unknown lane"):
        lanes_shown(["preliminary"])


@pytest.mark.slow
def test_simulated_demonstration_replays(tmp_path):
    simulate = pytest.importorskip("services.sensor_sim.simulate")
    recording = simulate.simulate("stamping", 0)
    rrd = save(tmp_path, replay(recording))
    t, _ = rrd.column(core.FORCE, "Scalars:scalars")
    assert len(t) == pytest.approx(len(recording.ft_t) / 5, abs=2)
    truth = [s for s in rrd.states(lane("truth")) if s[1]]
    assert [s[1] for s in truth] == [s["label"] for s in recording.truth]
    assert "/cell/objects" in rrd.static or "/cell/fixtures" in rrd.static
