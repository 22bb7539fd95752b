"""The live segmenter under faults: samples lost on the way (a gap is bridged, warned about and counted, the
demonstration is still segmented), a sensor stream that stops mid-demonstration (closed at its last sample
after the stream timeout, or when another demonstration starts), and a worker that lags (the service queue
holds the backlog: nothing dropped)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from services.segmenter.core import segment_signals
from services.segmenter.model import SegmentationModel, load_model
from services.segmenter.online import OnlineSegmenter
from services.segmenter.resample import prepare
from services.segmenter.service import DEFAULT_MODEL, SegmenterService, SegmenterSettings
from services.sensor_sim.simulate import simulate
from shared import keys, schema
from shared.grid import check_recording
from shared.recording import Recording
from shared.service import Service, call
from shared.session import open_session
from tests.conftest import serving, wait_for

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]
STREAMS = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL)


@pytest.fixture(scope="module")
def model() -> SegmentationModel:
    return load_model(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def rec() -> Recording:
    return simulate("stamping-incorrect", 5)


def _without(rec: Recording, t_from: float, t_to: float) -> Recording:
    """The recording with every ft, pose and gripper sample in [t_from, t_to) lost."""
    return Recording.from_messages([(k, m) for k, t, m in rec.messages()
                                    if not (k in STREAMS[:3] and t_from <= t < t_to)])


def _skills(seg: Any) -> list[tuple[str, float, float]]:
    return [(s["label"], s["start"], s["end"]) for s in seg.skills("combined")]


def _wire(final: dict[str, Any]) -> list[tuple[str, float, float]]:
    return [(s["label"], s["t_start"], s["t_end"]) for s in final["skills"]]


def _offline(svc: SegmenterService, demo_id: str) -> list[tuple[str, float, float]]:
    """The offline segmentation (gaps bridged) of the samples the service took in for `demo_id` (on a loaded
    machine a few more may be lost on the way than the test left out)."""
    return _skills(segment_signals(prepare(svc._recent[demo_id], max_gap=None), svc.model))


def test_a_gap_is_bridged_online_as_offline_with_max_gap_none(model, rec) -> None:
    t_gap = rec.t0 + 0.6 * (rec.t1 - rec.t0)
    holed = _without(rec, t_gap, t_gap + 1.5)
    with pytest.raises(ValueError, match=r"robot/ft: gap of 1\.50\d s"):
        check_recording(holed)  # the offline default: refused with one line
    online = OnlineSegmenter(model)
    for key, t, msg in holed.messages():
        online.push(key, msg, t)
    assert [(k, round(g, 2)) for k, _, g in online.gaps] == [(keys.ROBOT_FT, 1.5), (keys.ROBOT_POSE, 1.5)]
    assert all(before < t_gap for _, before, _ in online.gaps)
    bridged = segment_signals(prepare(holed, max_gap=None), model)
    assert _skills(online.finish()) == _skills(bridged)
    # without a gap nothing is listed (and online equals the offline default, as tests elsewhere check)
    whole = OnlineSegmenter(model)
    for key, t, msg in rec.messages():
        whole.push(key, msg, t)
    assert whole.gaps == []


def _put(session: zenoh.Session, key: str, msg: dict[str, Any]) -> None:
    session.put(key, schema.encode(key, msg), congestion_control=zenoh.CongestionControl.BLOCK)


def _stream(session: zenoh.Session, rec: Recording, until: float = np.inf, since: float = -np.inf) -> None:
    for i, (key, t, msg) in enumerate(rec.messages()):
        if key in STREAMS and since < t <= until:
            _put(session, key, msg)
            if i % 500 == 0:
                time.sleep(0.01)


def _finals(session: zenoh.Session) -> tuple[list[dict[str, Any]], Any]:
    got: list[dict[str, Any]] = []
    sub = session.declare_subscriber(keys.GRAPH_FINAL, lambda x: got.append(
        schema.decode(keys.GRAPH_FINAL, x.payload.to_bytes())))
    return got, sub


def test_service_segments_a_demonstration_with_lost_samples_and_says_so(zsettings, model, rec, caplog) -> None:
    t_gap = rec.t0 + 0.4 * (rec.t1 - rec.t0)
    holed = _without(rec, t_gap, t_gap + 3.0)
    caplog.set_level(logging.WARNING, logger="intap.segmenter")
    with serving(SegmenterService(zsettings, model=model)) as (svc,), open_session(zsettings) as s:
        finals, sub = _finals(s)
        time.sleep(0.5)
        _put(s, keys.TEACH_STATE, {"t": holed.t0, "recording": True, "demo_id": "holed"})
        time.sleep(0.3)
        _stream(s, holed)
        time.sleep(0.3)
        _put(s, keys.TEACH_STATE, {"t": holed.t1, "recording": False, "demo_id": "holed"})
        wait_for(lambda: finals, 60, "graph/final")
        health = call(s, keys.service_health("segmenter"))
        sub.undeclare()
    assert finals[0]["demo_id"] == "holed"
    assert _wire(finals[0]) == _offline(svc, "holed")
    assert health["counters"]["gaps_bridged"] >= 2 and health["counters"].get("demos_failed", 0) == 0
    assert health["counters"].get("dropped.queue_full", 0) == 0
    warned = [r.getMessage() for r in caplog.records if "gap of 3.0" in r.getMessage()]
    assert len(warned) == 2 and all("bridged" in m and "holed" in m for m in warned), warned
    said = finals[0]["warnings"]  # and graph/final says it too (the store and the page can show it)
    assert len(said) == 2 and all("gap of 3.0" in w and "bridged" in w for w in said), said


def test_a_stream_that_stops_closes_the_demonstration_at_its_last_sample(zsettings, model, rec) -> None:
    cut = rec.t0 + 0.7 * (rec.t1 - rec.t0)
    config = SegmenterSettings(stream_timeout_s=1.0)
    with serving(SegmenterService(zsettings, config, model=model)) as (svc,), open_session(zsettings) as s:
        finals, sub = _finals(s)
        time.sleep(0.5)
        _put(s, keys.TEACH_STATE, {"t": rec.t0, "recording": True, "demo_id": "stopped"})
        time.sleep(0.3)
        _stream(s, rec, until=cut)  # then nothing: the cell died mid-demonstration
        wait_for(lambda: finals, 30, "graph/final of the stopped demonstration")
        health = call(s, keys.service_health("segmenter"))
        assert not health["recording"] and health["counters"]["demos_stream_stopped"] == 1
        # the cell restarts (its clock from the start again): the next demonstration is taken as usual
        t0 = rec.t0 + 1.0
        _stream(s, rec, until=t0 + 0.5)
        _put(s, keys.TEACH_STATE, {"t": t0, "recording": True, "demo_id": "next"})
        _stream(s, rec, since=t0 + 0.5)
        _put(s, keys.TEACH_STATE, {"t": rec.t1, "recording": False, "demo_id": "next"})
        wait_for(lambda: len(finals) == 2, 60, "graph/final of the next demonstration")
        health = call(s, keys.service_health("segmenter"))
        sub.undeclare()
    assert not any(k.startswith("rejected.") for k in health["counters"]), health["counters"]
    assert finals[0]["demo_id"] == "stopped" and _wire(finals[0]) == _offline(svc, "stopped")
    assert any("sensor stream stopped" in w for w in finals[0]["warnings"]), finals[0]
    assert "warnings" not in finals[1]
    assert svc._recent["stopped"].ft_t[-1] == pytest.approx(cut, abs=0.01)  # closed at its last sample
    assert finals[1]["demo_id"] == "next" and _wire(finals[1]) == _offline(svc, "next")
    taken = svc._recent["next"].ft_t
    assert taken[0] >= t0 and np.all(np.diff(taken) > 0)  # nothing of the stopped stream's pre-roll
    assert len(taken) >= 0.95 * np.count_nonzero(np.asarray(rec.ft_t) >= t0)


def test_a_new_demonstration_closes_the_open_one(zsettings, model, rec) -> None:
    cut = rec.t0 + 0.5 * (rec.t1 - rec.t0)
    with serving(SegmenterService(zsettings, model=model)) as (svc,), open_session(zsettings) as s:
        finals, sub = _finals(s)
        time.sleep(0.5)
        _put(s, keys.TEACH_STATE, {"t": rec.t0, "recording": True, "demo_id": "first"})
        time.sleep(0.3)
        _stream(s, rec, until=cut)
        time.sleep(0.5)
        _put(s, keys.TEACH_STATE, {"t": cut + 5.0, "recording": True, "demo_id": "second"})
        wait_for(lambda: finals, 30, "graph/final of the first demonstration")
        health = call(s, keys.service_health("segmenter"))
        sub.undeclare()
    assert finals[0]["demo_id"] == "first" and _wire(finals[0]) == _offline(svc, "first")
    assert svc._recent["first"].ft_t[-1] == pytest.approx(cut, abs=0.01)
    assert health["recording"] and health["demo_id"] == "second"


class _Stalling(Service):
    """A service whose worker stalls on its first sample until `go` is set (as a loaded machine's may)."""

    name = "stalling"

    def __init__(self, *args: Any, go: threading.Event) -> None:
        super().__init__(*args)
        self.go = go
        self.seen = 0

    def setup(self) -> None:
        self.subscribe(keys.ROBOT_FT, self._on_ft)

    def _on_ft(self, msg: dict[str, Any]) -> None:
        if not self.seen:
            self.go.wait(60)
        self.seen += 1


def test_a_lagging_worker_loses_no_sample(zsettings) -> None:
    n = 20_000  # 13 s of robot/ft + robot/pose + robot/gripper at 500 Hz each: more than the old queue held
    sent = threading.Event()
    svc = _Stalling(zsettings, go=sent)
    with serving(svc), open_session(zsettings) as s:
        pub = s.declare_publisher(keys.ROBOT_FT, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)
        for i in range(n):
            pub.put(schema.encode(keys.ROBOT_FT, {"t": i * 0.002, "f": [0.0, 0.0, 1.0], "tau": [0.0, 0.0, 0.0]}))
        wait_for(lambda: svc._queue.qsize() >= n - 1, 30, "every sample queued")
        sent.set()
        wait_for(lambda: svc.seen == n, 60, f"{n} samples handled")
        health = call(s, keys.service_health("stalling"))
    assert health["counters"].get("dropped.queue_full", 0) == 0
    assert health["counters"]["received.robot/ft"] == n
    assert health["queue_max"] >= n - 1  # the backlog was longer than the old queue (10 000) held


class _TinyQueue(_Stalling):
    name = "tiny-queue"
    queue_size = 100


def test_a_worker_stalled_past_its_queue_counts_and_logs_the_drops(zsettings, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="intap.tiny-queue")
    sent = threading.Event()
    svc = _TinyQueue(zsettings, go=sent)
    with serving(svc), open_session(zsettings) as s:
        pub = s.declare_publisher(keys.ROBOT_FT, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)
        for i in range(1000):
            pub.put(schema.encode(keys.ROBOT_FT, {"t": i * 0.002, "f": [0.0, 0.0, 1.0], "tau": [0.0, 0.0, 0.0]}))
        wait_for(lambda: svc._queue.full(), 30, "the queue to fill")
        time.sleep(0.5)
        sent.set()
        wait_for(lambda: svc._queue.empty() and svc.seen > 1, 30, "the backlog handled")
        health = call(s, keys.service_health("tiny-queue"))
    dropped = health["counters"]["dropped.queue_full"]
    assert dropped == 1000 - health["counters"]["received.robot/ft"] > 0
    warned = [r.getMessage() for r in caplog.records if "queue full" in r.getMessage()]
    assert warned and f"({dropped} in all)" in warned[-1], warned


def test_an_estimated_tool_that_holds_from_the_past_is_in_place_in_the_final_graph(zsettings, model) -> None:
    """The tool estimator publishes a payload change about a second after it happened, with `t` where it
    happened: the online grid could only use it from its arrival, so graph/final is the segmentation of the
    demonstration with every tool in place (the offline result of the same samples and tools)."""
    stamping = simulate("stamping", 3)
    late = 1.0
    with serving(SegmenterService(zsettings, model=model)) as (svc,), open_session(zsettings) as s:
        finals, sub = _finals(s)
        time.sleep(0.5)
        _put(s, keys.TEACH_STATE, {"t": stamping.t0, "recording": True, "demo_id": "estimated"})
        time.sleep(0.3)
        pending: list[tuple[float, dict[str, Any]]] = []
        for i, (key, t, msg) in enumerate(stamping.messages()):
            while pending and pending[0][0] + late <= t:
                t_tool, tool = pending.pop(0)
                _put(s, keys.ROBOT_TOOL, {**tool, "source": "estimated", "t": t_tool})
            if key == keys.ROBOT_TOOL:
                pending.append((t, msg))
            elif key in STREAMS:
                _put(s, key, msg)
                if i % 500 == 0:
                    time.sleep(0.01)
        _put(s, keys.TEACH_STATE, {"t": stamping.t1, "recording": False, "demo_id": "estimated"})
        wait_for(lambda: finals, 60, "graph/final")
        health = call(s, keys.service_health("segmenter"))
        sub.undeclare()
    assert health["counters"]["demos_retro_tool"] == 1
    taken = svc._recent["estimated"]
    assert len(taken.tools) >= 2  # the gripper, then gripper + stamp from where the fingers closed, ...
    assert _wire(finals[0]) == _offline(svc, "estimated")
