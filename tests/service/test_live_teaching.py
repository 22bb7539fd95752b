"""Live teaching end to end over a real Zenoh router: cell -> online segmenter -> task-graph store.

The simulated person demonstrates on the live cell; the segmenter publishes the growing graph and the final
one; the store appends it with its samples. The final online graph equals the offline segmentation of the
same messages, recorded here as they arrived.
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.segmenter.core import segment_recording
from services.segmenter.service import DEFAULT_MODEL, SegmenterService
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.recording import Recording
from shared.service import call
from shared.session import open_session
from tests.conftest import serving, wait_for

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]


@pytest.fixture
def system(zsettings, tmp_path):
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")), SegmenterService(zsettings),
                 SimService(zsettings, speed=8.0)) as (_, seg, _):
        yield seg


def test_teaching_the_stamping_scenario_fills_the_store_and_online_equals_offline(system, zsettings):
    recorded: list[tuple[str, dict[str, Any]]] = []
    preliminary: list[dict[str, Any]] = []
    finals: list[dict[str, Any]] = []
    streams = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL, keys.TEACH_STATE)

    def keep(key: str):
        return lambda s: recorded.append((key, schema.decode(key, s.payload.to_bytes())))

    with open_session(zsettings) as s:
        subs = [s.declare_subscriber(k, keep(k)) for k in streams]
        subs.append(s.declare_subscriber(keys.GRAPH_PRELIMINARY, lambda x: preliminary.append(
            schema.decode(keys.GRAPH_PRELIMINARY, x.payload.to_bytes()))))
        subs.append(s.declare_subscriber(keys.GRAPH_FINAL, lambda x: finals.append(
            schema.decode(keys.GRAPH_FINAL, x.payload.to_bytes()))))
        time.sleep(0.5)
        reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 4}, timeout=180)
        end = time.monotonic() + 20
        while not finals and time.monotonic() < end:
            time.sleep(0.1)
        assert finals, "no graph/final"
        graph = call(s, keys.GRAPH_CURRENT)
        end = time.monotonic() + 10
        while not graph["skills"] and time.monotonic() < end:
            time.sleep(0.2)
            graph = call(s, keys.GRAPH_CURRENT)
        health = call(s, keys.service_health("segmenter"))
        for sub in subs:
            sub.undeclare()

    final = finals[-1]
    assert final["demo_id"] == reply["demo_id"]
    labels = [x["label"] for x in final["skills"]]
    truth = [x["label"] for x in reply["truth"]]
    # the task's skills, in order (a surplus Press from a forceful set-down may stand before the Place)
    core = [x for x in labels if x != "move"]
    assert core[0] == "pick" and core[-1] == "place" and core.count("press") >= 2, labels
    assert [x for x in truth if x != "move"][:2] == ["pick", "press"]
    # the graph grew live, with every stage of the thesis's colour code
    statuses = {sk["status"] for msg in preliminary for sk in msg["skills"]}
    assert {"predicting", "preliminary", "final"} <= statuses, statuses
    assert [p["rev"] for p in preliminary] == sorted(p["rev"] for p in preliminary)
    # the store appended the demonstration, with samples for each skill
    assert [x["label"] for x in graph["skills"]] == labels
    assert not any(k.startswith(("errors", "rejected")) for k in health["counters"]), health["counters"]

    # offline: the same messages, segmented by `intap segment`'s code
    t0 = next(m["t"] for k, m in recorded if k == keys.TEACH_STATE and m["recording"])
    t1 = next(m["t"] for k, m in recorded if k == keys.TEACH_STATE and not m["recording"] and m["t"] > t0)
    kept = [(k, m) for k, m in recorded if k != keys.TEACH_STATE and t0 <= m["t"] <= t1]
    rec = Recording.from_messages(kept)
    offline = segment_recording(rec, system.model).skills("combined")
    assert [(x["label"], x["t_start"], x["t_end"]) for x in final["skills"]] == [
        (x["label"], x["start"], x["end"]) for x in offline]


def test_a_restarted_segmenter_goes_on_with_the_next_demonstration(zsettings, tmp_path):
    finals: list[dict[str, Any]] = []
    first = SegmenterService(zsettings)
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")),
                 SimService(zsettings, speed=10.0), first), open_session(zsettings) as s:
        sub = s.declare_subscriber(keys.GRAPH_FINAL, lambda x: finals.append(
            schema.decode(keys.GRAPH_FINAL, x.payload.to_bytes())))
        call(s, keys.SIM_TEACHER, {"scenario": "stamping-incorrect", "seed": 1}, timeout=180)
        wait_for(lambda: len(finals) == 1, 20, "the first graph/final")
        first.stop()  # as if it crashed between demonstrations, then came back
        with serving(SegmenterService(zsettings)):
            reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping-incorrect", "seed": 2}, timeout=180)
            wait_for(lambda: len(finals) == 2, 20, "the second graph/final")
            wait_for(lambda: len({x["demo_id"] for x in call(s, keys.GRAPH_CURRENT)["skills"]}) == 2, 20,
                     "skills of both demonstrations in the store")
            graph = call(s, keys.GRAPH_CURRENT)
        sub.undeclare()
    assert finals[1]["demo_id"] == reply["demo_id"] != finals[0]["demo_id"]
    # the store appended the second demonstration after the first (teaching continues from the end)
    assert [x["demo_id"] for x in graph["skills"]] == (
        [finals[0]["demo_id"]] * len(finals[0]["skills"]) + [finals[1]["demo_id"]] * len(finals[1]["skills"]))
