"""A segmenter whose worker lags publishes the newest skill list when it has caught up, not every step."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
import zenoh

from services.segmenter.service import SegmenterService
from services.sensor_sim.simulate import simulate
from shared import keys, schema
from shared.session import open_session
from tests.conftest import serving, wait_for

pytestmark = pytest.mark.slow


class _StallsAtTheStart(SegmenterService):
    """Its worker stalls on the first teach/state until `go` is set (as a loaded machine's may)."""

    def __init__(self, *args: Any, go: threading.Event) -> None:
        super().__init__(*args)
        self.go = go

    def _on_state(self, msg: dict[str, Any]) -> None:
        self.go.wait(60)
        super()._on_state(msg)


def test_a_backlog_is_published_where_the_worker_got_to(zsettings) -> None:
    rec = simulate("stamping", 11)
    wanted = (keys.TEACH_STATE, keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL)
    msgs = [(k, t, m) for k, t, m in rec.messages() if k in wanted]
    start = next(i for i, (k, _, m) in enumerate(msgs) if k == keys.TEACH_STATE and m["recording"])
    msgs = msgs[start:start + 8000]  # the start of the demonstration and ~9 s of samples; no end
    last_t = max(t for k, t, _ in msgs if k != keys.TEACH_STATE)
    go = threading.Event()
    svc = _StallsAtTheStart(zsettings, go=go)
    got: list[dict[str, Any]] = []
    with serving(svc), open_session(zsettings) as s:
        sub = s.declare_subscriber(keys.GRAPH_PRELIMINARY, lambda x: got.append(
            schema.decode(keys.GRAPH_PRELIMINARY, x.payload.to_bytes())))
        pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in wanted}
        wait_for(lambda: all(p.matching_status for p in pubs.values()), 30, "the segmenter's subscriptions")
        for key, _, msg in msgs:
            pubs[key].put(schema.encode(key, msg))
        # (a few samples of other keys may come before the teach/state the worker stalls on: handled already)
        def done() -> int:
            return svc._queue.qsize() + sum(v for k, v in list(svc.counters.items()) if k.startswith("received."))

        try:
            wait_for(lambda: done() >= len(msgs), 30, lambda: f"every message queued ({done()} of {len(msgs)})")
        finally:
            go.set()
        wait_for(lambda: svc._queue.empty() and svc.demo is not None and got and got[-1]["rev"] == svc.demo.online.rev,
              60, lambda: f"the backlog handled and published ({len(got)} published, {svc._queue.qsize()} queued)")
        time.sleep(0.3)
        sub.undeclare()
        rev = svc.demo.online.rev
    # every change of the skill list counted a revision; only a few of them went out, the last one the newest
    assert rev > 20 and len(got) < rev / 4, (len(got), rev)
    assert got[-1]["rev"] == rev and got[-1]["skills"] and got[-1]["t_data"] <= last_t
    assert [m["rev"] for m in got] == sorted({m["rev"] for m in got})
