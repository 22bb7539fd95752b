"""What a plain zenoh-python client prints, doing what zenoh-python's own examples do: `z_get.py` prints
`reply.ok.payload.to_string()` (or the error's), `z_sub.py` prints `sample.payload.to_string()`. Queries with
`format=json` get JSON replies (and refusals); the `json/<key>` mirror carries the JSON text of what a service
publishes, while something subscribes to it. Real router, a real graph store and a real service publishing."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from services.graph_store.service import GraphStoreService, StoreSettings
from shared import keys
from shared.service import Service, call
from shared.session import open_session
from tests.conftest import serving, wait_for


class FtPublisher(Service):
    """Publishes robot/ft at 100 Hz, as the robot (simulated or real) does at 500 Hz."""

    name = "ft-test"
    tick_period = 0.01

    def setup(self) -> None:
        self.t = 0.0

    def on_tick(self) -> None:
        self.t += 0.01
        self.publish(keys.ROBOT_FT, {"t": self.t, "f": [1.0, -2.0, 9.81], "tau": [0.0, 0.5, 0.0]}, drop=True)


def plain_session(router: str) -> zenoh.Session:
    """A session as the examples open one: no namespace, full keys."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    return zenoh.open(conf)


def z_get(session: zenoh.Session, selector: str) -> list[str]:
    """What z_get.py prints: each reply's payload as text (it raises on bytes that are not UTF-8)."""
    out = []
    for reply in session.get(selector, timeout=5.0):
        out.append(reply.ok.payload.to_string() if reply.ok is not None else reply.err.payload.to_string())
    return out


@pytest.mark.slow
def test_plain_queries_with_format_json_print_json(router, zsettings, tmp_path):
    ns = zsettings.namespace
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db"))), \
            open_session(zsettings) as ours, plain_session(router) as s:
        time.sleep(0.3)
        (text,) = z_get(s, f"{ns}/graph/current?format=json")
        assert json.loads(text) == {"rev": 0, "skills": [], "v": 1}
        call(ours, keys.edit("insert"), {"index": 0, "skill": {"label": "press", "t_start": 0.0, "t_end": 1.0}})
        # an edit with two selector parameters, in the URL style (&) and Zenoh's (;)
        (text,) = z_get(s, f"{ns}/graph/edit/relabel?index=0&label=Slide;format=json")
        reply = json.loads(text)
        assert reply["ok"] is True and reply["rev"] == 2, reply
        (text,) = z_get(s, f"{ns}/graph/current?format=json")
        graph = json.loads(text)
        assert [sk["label"] for sk in graph["skills"]] == ["slide"] and graph["rev"] == 2
        # a refusal is JSON too
        (text,) = z_get(s, f"{ns}/graph/edit/relabel?format=json&index=7&label=slide")
        assert json.loads(text)["error"] == "bad_index"
        (text,) = z_get(s, f"{ns}/graph/current?format=yaml")
        err = json.loads(z_get(s, f"{ns}/graph/current?format=json&rev=1")[0])
        assert err["error"] == "bad_request", err
        # without the switch the reply stays msgpack: not text (what z_get.py crashed on)
        (reply,) = list(s.get(f"{ns}/graph/current", timeout=5.0))
        raw = reply.ok.payload.to_bytes()
        assert raw[:1] != b"{" and str(reply.ok.encoding).startswith("application/msgpack")
    assert "format='yaml'" in text and "msgpack, json" in text


def test_a_plain_subscriber_prints_the_json_mirror_of_robot_ft(router, zsettings):
    ns = zsettings.namespace
    publisher = FtPublisher(zsettings)
    with serving(publisher), plain_session(router) as s:
        wait_for(lambda: keys.ROBOT_FT in publisher._mirrors, 5, "the robot/ft JSON mirror", every=0.05)
        mirror = publisher._mirrors[keys.ROBOT_FT]
        time.sleep(0.3)
        assert not mirror.matching  # nobody listens: the mirror puts nothing
        printed: list[str] = []
        sub = s.declare_subscriber(f"{ns}/json/robot/ft", lambda sample: printed.append(sample.payload.to_string()))
        wait_for(lambda: len(printed) >= 5, 5, "five JSON robot/ft samples printed", every=0.05)
        assert mirror.matching
        msgs = [json.loads(p) for p in printed]
        assert len(msgs) >= 5
        assert all(m["f"] == [1.0, -2.0, 9.81] and m["tau"] == [0.0, 0.5, 0.0] and m["t"] > 0 for m in msgs)
        assert [m["t"] for m in msgs] == sorted(m["t"] for m in msgs)
        sub.undeclare()
        # the last subscriber left: the mirror stops
        wait_for(lambda: not mirror.matching, 5, "the mirror to see no subscriber", every=0.05)
