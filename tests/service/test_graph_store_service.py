"""The graph-store service over a real Zenoh router: edits, undo, bad input, demonstrations, kill -9, CLI."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from cli.main import main as intap
from services.graph_store.service import GraphStoreService, StoreSettings, default_db
from shared import keys, schema
from shared.service import RemoteError, call
from shared.session import open_session
from tests.conftest import serving, wait_for


@contextlib.contextmanager
def running(zsettings, db) -> Iterator[GraphStoreService]:
    with serving(GraphStoreService(zsettings, StoreSettings(db=db, final_grace_s=0.5))) as (svc,):
        yield svc


@pytest.fixture
def store(zsettings, tmp_path):
    with running(zsettings, tmp_path / "graph.db") as svc:
        yield svc


def edit(session, op: str, **args: Any) -> dict[str, Any]:
    return call(session, keys.edit(op), args)


def labels(session) -> list[str]:
    return [s["label"] for s in call(session, keys.GRAPH_CURRENT)["skills"]]


def health(session) -> dict[str, Any]:
    return call(session, keys.service_health("graph-store"))


@pytest.mark.slow
def test_each_edit_and_undo_redo_over_zenoh(store, client):
    published: list[dict[str, Any]] = []
    sub = client.declare_subscriber(keys.GRAPH_CURRENT, lambda s: published.append(
        schema.decode(keys.GRAPH_CURRENT, s.payload.to_bytes())))
    time.sleep(0.2)
    revs = []
    for i, label in enumerate(["move", "press", "press", "move", "pick"]):
        skill = {"label": label, "t_start": i, "t_end": i + 1}
        revs.append(edit(client, "insert", index=i, skill=skill)["rev"])
    assert labels(client) == ["move", "press", "press", "move", "pick"]
    revs.append(edit(client, "relabel", index=3, label="slide")["rev"])
    assert labels(client) == ["move", "press", "press", "slide", "pick"]
    revs.append(edit(client, "merge")["rev"])
    graph = call(client, keys.GRAPH_CURRENT)
    assert [s["label"] for s in graph["skills"]] == ["move", "press", "slide", "pick"]
    assert (graph["skills"][1]["t_start"], graph["skills"][1]["t_end"]) == (1.0, 3.0)
    assert [s["index"] for s in graph["skills"]] == [0, 1, 2, 3]
    revs.append(edit(client, "remove", index=0)["rev"])
    assert labels(client) == ["press", "slide", "pick"]
    revs.append(edit(client, "delete_from", index=1)["rev"])
    assert labels(client) == ["press"]
    revs.append(edit(client, "clear")["rev"])
    assert labels(client) == []
    for expected in (["press"], ["press", "slide", "pick"], ["move", "press", "slide", "pick"],
                     ["move", "press", "press", "slide", "pick"]):
        revs.append(edit(client, "undo")["rev"])
        assert labels(client) == expected
    revs.append(edit(client, "redo")["rev"])
    assert labels(client) == ["move", "press", "slide", "pick"]
    assert revs == list(range(1, len(revs) + 1))
    wait_for(lambda: published and published[-1]["rev"] == revs[-1], 3)
    assert [p["rev"] for p in published] == revs
    sub.undeclare()
    h = health(client)
    assert h["rev"] == revs[-1] and h["can_undo"] and h["can_redo"]


def test_an_edit_by_selector_as_people_type_it(store, client):
    """A generic Zenoh tool's query: parameters separated by `&` as in a URL (or Zenoh's `;`), a label as
    `intap graph show` prints it (`Pick`, `Open Gripper`); an unknown one is named with both forms."""
    for i, label in enumerate(["move", "press", "move"]):
        edit(client, "insert", index=i, skill={"label": label, "t_start": i, "t_end": i + 1})

    def by_selector(text: str) -> dict[str, Any]:
        (reply,) = list(client.get(f"{keys.edit('relabel')}?{text}", timeout=5))
        assert reply.ok is not None, schema.unpack(reply.err.payload.to_bytes())
        return schema.unpack(reply.ok.payload.to_bytes())

    by_selector("index=1&label=Slide")
    assert labels(client) == ["move", "slide", "move"]
    by_selector("index=2;label=Open Gripper")
    assert labels(client) == ["move", "slide", "open_gripper"]
    assert edit(client, "relabel", index=0, label="Peg-in-hole")["ok"]
    assert labels(client)[0] == "peg_in_hole"
    with pytest.raises(RemoteError) as e:
        edit(client, "relabel", index=0, label="Wiggle")
    assert e.value.code == "unknown_label" and "press (Press)" in e.value.message and "user (User Interaction)" \
        in e.value.message, e.value.message


def test_idempotent_edit_over_zenoh(store, client):
    edit(client, "insert", index=0, skill={"label": "move"})
    first = edit(client, "insert", index=0, skill={"label": "user"}, id="abc")
    assert edit(client, "insert", index=0, skill={"label": "user"}, id="abc") == first
    assert labels(client) == ["user", "move"]


BAD = [
    ("graph/edit/relabel", {"index": 9, "label": "move"}, "bad_index"),
    ("graph/edit/relabel", {"index": 0, "label": "dance"}, "unknown_label"),
    ("graph/edit/relabel", {"index": 0, "label": 3}, "unknown_label"),
    ("graph/edit/relabel", {"label": "move"}, "bad_request"),
    ("graph/edit/remove", {"index": -1}, "bad_request"),
    ("graph/edit/remove", {"index": 2.5}, "bad_request"),
    ("graph/edit/remove", {"index": True}, "bad_request"),
    ("graph/edit/remove?index=abc", {}, "bad_request"),
    ("graph/edit/insert", {"index": 0, "skill": {"label": "move", "t_start": "soon"}}, "bad_request"),
    ("graph/edit/merge", {"all": True}, "bad_request"),
    ("graph/edit/redo", {}, "nothing_to_redo"),
    ("graph/edit/explode", {}, "unknown_op"),
    ("graph/current?x=1", {}, "bad_request"),
    ("skills/abc", {}, "bad_request"),
    ("skills/2", {}, "bad_index"),
    ("skills/0?rev=77", {}, "stale_rev"),
]


@pytest.mark.slow
def test_bad_input_gets_an_error_reply_a_counter_and_changes_nothing(store, client):
    edit(client, "insert", index=0, skill={"label": "move"})
    edit(client, "insert", index=1, skill={"label": "press"})
    before = call(client, keys.GRAPH_CURRENT)
    for key, args, code in BAD:
        with pytest.raises(RemoteError) as e:
            call(client, key, args)
        assert e.value.code == code, (key, args, e.value)
        assert e.value.message, key
    replies = list(client.get(keys.edit("remove"), payload=b"\xc1\xc1", timeout=2))  # undecodable
    assert len(replies) == 1 and replies[0].err is not None
    assert schema.unpack(replies[0].err.payload.to_bytes())["error"] == "bad_request"
    client.put(keys.GRAPH_FINAL, schema.pack({"demo_id": "dX", "skills": [{"label": "move"}]}))
    client.put(keys.GRAPH_FINAL, b"\x00garbage")
    wait_for(lambda: health(client)["counters"].get("rejected.graph/final") == 2, 3)
    assert call(client, keys.GRAPH_CURRENT) == before
    counters = health(client)["counters"]
    assert counters["refused.bad_request"] >= 8 and counters["refused.bad_index"] == 2
    assert counters["refused.unknown_label"] == 2 and counters["refused.stale_rev"] == 1
    # a selector's index is text: "1" is accepted
    assert call(client, "graph/edit/remove?index=1", {})["ok"] is True
    assert labels(client) == ["move"]


def put(session, key: str, msg: dict[str, Any]) -> None:
    session.put(key, schema.encode(key, msg))


def demonstrate(session, demo: str, t0: float, n: int = 100, end_state: bool = True, early: int = 0) -> None:
    """A demonstration as a robot and the teach pedal publish it: 100 Hz, n samples from t0; the first
    `early` samples come before the teach/state that starts the recording."""
    for i in range(n):
        if i == early:
            time.sleep(0.1)
            put(session, keys.TEACH_STATE, {"t": t0, "recording": True, "demo_id": demo})
            time.sleep(0.1)
        t = t0 + i / 100
        put(session, keys.ROBOT_FT, {"t": t, "f": [float(i), 0, 1], "tau": [0, 0, 0]})
        put(session, keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        put(session, keys.ROBOT_GRIPPER, {"t": t, "width": 1.0 if i < n // 2 else 0.0, "status": -1})
    if end_state:
        put(session, keys.TEACH_STATE, {"t": t0 + n / 100, "recording": False, "demo_id": demo})


def final(demo: str, spans: list[tuple[str, float, float]]) -> dict[str, Any]:
    return {"demo_id": demo, "skills": [
        {"index": i, "id": f"{demo}-{i}", "label": lab, "t_start": a, "t_end": b, "status": "final",
         "demo_id": demo} for i, (lab, a, b) in enumerate(spans)]}


@pytest.mark.slow
def test_demonstrations_append_with_their_samples(store, client):
    put(client, keys.ROBOT_TOOL, {"name": "gripper", "mass": 1.2, "com": [0, 0, 0.08]})
    demonstrate(client, "d1", 10.0)
    put(client, keys.GRAPH_FINAL, final("d1", [("move", 10.0, 10.5), ("pick", 10.5, 10.99)]))
    wait_for(lambda: len(labels(client)) == 2, 3)
    one = call(client, keys.skill(1))
    assert (one["label"], one["demo_id"], one["status"], one["has_data"]) == ("pick", "d1", "final", True)
    assert one["ft_t"][0] == pytest.approx(10.5) and one["ft_t"][-1] == pytest.approx(10.99)
    assert len(one["ft"]) == 50 and [row[0] for row in one["ft"]] == [float(i) for i in range(50, 100)]
    assert len(one["pose"][0]) == 7 and len(one["grip"][0]) == 2 and one["grip"][-1][0] == 0.0
    assert one["tool"] == {"name": "gripper", "mass": 1.2, "com": [0, 0, 0.08]}
    assert one["id"] != "d1-1" and one["rev"] == 1
    put(client, keys.TEACH_STATE, {"t": 11.5, "recording": True, "demo_id": "d1"})  # stored already
    wait_for(lambda: health(client)["counters"]["received.teach/state"] == 3, 3)
    assert health(client)["recording"] == []

    # teaching continues from the end; here the teach/state comes after the first samples, and the
    # graph/final before the end of the recording: the samples are taken by their times
    demonstrate(client, "d2", 20.0, end_state=False, early=3)
    put(client, keys.GRAPH_FINAL, final("d2", [("pick", 20.0, 20.3), ("press", 20.3, 20.99)]))
    wait_for(lambda: labels(client) == ["move", "pick", "pick", "press"], 3)
    put(client, keys.TEACH_STATE, {"t": 21.0, "recording": False, "demo_id": "d2"})
    second = call(client, keys.skill(2))
    assert second["ft_t"][0] == 20.0 and second["ft"][0][0] == 0.0 and len(second["ft_t"]) == 31
    assert len(second["pose_t"]) == 31 and len(second["grip_t"]) == 31
    press = call(client, keys.skill(3))
    assert len(press["ft_t"]) == 70 and press["ft_t"][-1] == pytest.approx(20.99)

    put(client, keys.GRAPH_FINAL, final("d2", [("pick", 20.0, 20.3)]))  # the same demo again: ignored
    wait_for(lambda: health(client)["counters"].get("duplicate_final") == 1, 3)
    edit(client, "merge")
    merged = call(client, keys.skill(1))
    assert (merged["t_start"], merged["t_end"]) == (10.5, 20.3)
    assert len(merged["ft_t"]) == 50 + 31 and merged["ft_t"] == sorted(set(merged["ft_t"]))
    edit(client, "insert", index=0, skill={"label": "user"})
    bare = call(client, "skills/0")
    assert bare["has_data"] is False and bare["ft"] == [] and bare["tool"] is None
    edit(client, "clear")
    edit(client, "undo")
    assert call(client, keys.skill(2)) == {**merged, "index": 2, "rev": merged["rev"] + 3}

    put(client, keys.GRAPH_FINAL, final("d9", [("move", 1.0, 2.0)]))  # nothing was recorded for d9
    wait_for(lambda: len(labels(client)) == 5, 3)
    assert call(client, keys.skill(4))["has_data"] is False
    assert health(client)["counters"]["final_without_samples"] == 1


def stream(session, t0: float, n: int) -> None:
    """The robot's streams at 100 Hz, n samples from t0, outside any recording."""
    for i in range(n):
        t = t0 + i / 100
        put(session, keys.ROBOT_FT, {"t": t, "f": [-1.0, 0, 1], "tau": [0, 0, 0]})
        put(session, keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        put(session, keys.ROBOT_GRIPPER, {"t": t, "width": 1.0, "status": -1})


@pytest.mark.slow
def test_a_demonstration_right_after_a_robot_clock_restart_has_its_samples(store, client):
    stream(client, 500.0, 200)  # the robot idles, its recent samples kept in case a teach/state comes late
    stream(client, 0.0, 50)  # it restarted: its clock from zero
    demonstrate(client, "d1", 0.5)  # and the person teaches within a second
    put(client, keys.GRAPH_FINAL, final("d1", [("move", 0.5, 1.0), ("pick", 1.0, 1.49)]))
    wait_for(lambda: len(labels(client)) == 2, 3)
    move, pick = call(client, keys.skill(0)), call(client, keys.skill(1))
    assert move["has_data"] and pick["has_data"]
    assert move["ft_t"][0] == 0.5 and [row[0] for row in move["ft"]] == [float(i) for i in range(51)]
    assert pick["ft_t"][-1] == pytest.approx(1.49) and len(pick["pose_t"]) == len(pick["grip_t"]) == 50
    counters = health(client)["counters"]
    assert counters["clock_restarts"] == 1 and not any(k.startswith("rejected") for k in counters), counters


@pytest.mark.slow
def test_restart_serves_the_same_graph(zsettings, tmp_path, client):
    db = tmp_path / "graph.db"
    with running(zsettings, db):
        demonstrate(client, "d1", 0.0)
        put(client, keys.GRAPH_FINAL, final("d1", [("move", 0.0, 0.5), ("press", 0.5, 0.99)]))
        wait_for(lambda: len(labels(client)) == 2, 3)
        edit(client, "relabel", index=1, label="slide")
        before = call(client, keys.GRAPH_CURRENT), call(client, keys.skill(1))
    with running(zsettings, db):
        _wait_serving(client)
        assert (call(client, keys.GRAPH_CURRENT), call(client, keys.skill(1))) == before
        assert labels(client) == ["move", "slide"]
        edit(client, "undo")
        assert labels(client) == ["move", "press"]


def _start_store(db, router: str, ns: str, log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())", "graph-store",
         "--db", str(db), "--connect", router, "--namespace", ns], stdout=log, stderr=log)


def _wait_serving(session, proc: subprocess.Popen | None = None, timeout: float = 20.0) -> None:
    """Until the store answers on `graph/current` (its queryable takes a moment to reach the router)."""
    def answers() -> bool:
        assert proc is None or proc.poll() is None, "the graph store exited"
        call(session, keys.GRAPH_CURRENT, timeout=0.5)
        return True

    wait_for(answers, timeout, "the graph store to answer on graph/current", every=0.1, ignore=(RemoteError,))


@pytest.mark.slow
def test_sigkill_loses_no_acknowledged_edit(zsettings, router, tmp_path, client):
    db, ns = tmp_path / "graph.db", zsettings.namespace
    log = open(tmp_path / "store.log", "wb")
    proc = _start_store(db, router, ns, log)
    acked: dict[int, dict[str, Any]] = {}
    tried: list[int] = []
    try:
        _wait_serving(client, proc)

        def stream() -> None:
            for k in range(10_000):
                tried.append(k)
                try:
                    acked[k] = edit(client, "insert", index=0, id=f"e{k}",
                                    skill={"label": "move" if k % 2 else "press", "t_start": k, "t_end": k})
                except RemoteError:
                    return

        th = threading.Thread(target=stream)
        th.start()
        wait_for(lambda: len(acked) >= 40, 20)
        os.kill(proc.pid, signal.SIGKILL)
        th.join(10)
        proc.wait(5)
        assert tried[-1] not in acked and len(acked) == len(tried) - 1
        proc = _start_store(db, router, ns, log)
        _wait_serving(client, proc)
        graph = call(client, keys.GRAPH_CURRENT)
        stored = [s["t_start"] for s in graph["skills"]]
        last = max(r["rev"] for r in acked.values())
        assert set(stored) >= {float(k) for k in acked}, "an acknowledged edit was lost"
        assert stored == sorted(stored, reverse=True) and len(stored) in (len(acked), len(acked) + 1)
        assert graph["rev"] == len(stored) and graph["rev"] in (last, last + 1)
        # the edit in flight, sent again with its key: applied exactly once
        again = edit(client, "insert", index=0, id=f"e{tried[-1]}",
                     skill={"label": "move" if tried[-1] % 2 else "press", "t_start": tried[-1],
                            "t_end": tried[-1]})
        graph = call(client, keys.GRAPH_CURRENT)
        assert [s["t_start"] for s in graph["skills"]] == [float(k) for k in reversed(tried)]
        assert again["rev"] == len(tried)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
        log.close()


@pytest.mark.slow
def test_cli_show_and_edit(store, zsettings, capsys):
    z = ["--connect", zsettings.connect[0], "--namespace", zsettings.namespace]
    assert intap(["graph", "insert", "1", "Peg-in-hole", "--start", "1", "--end", "2.5", *z]) == 0
    assert intap(["graph", "insert", "2", "press", *z]) == 0
    assert intap(["graph", "relabel", "2", "close gripper", *z]) == 0
    assert "graph rev 3" in capsys.readouterr().out
    assert intap(["graph", "show", "--json", *z]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["rev"] == 3 and [s["label"] for s in shown["skills"]] == ["peg_in_hole", "close_gripper"]
    assert shown["skills"][1]["t_start"] == 2.5
    assert intap(["graph", "show", *z]) == 0
    table = capsys.readouterr().out
    assert "Peg-in-hole" in table and "Close Gripper" in table and "1.50" in table and "manual" in table
    rows = table.splitlines()
    assert rows[1].split()[:2] == ["1", "Peg-in-hole"] and rows[2].split()[:3] == ["2", "Close", "Gripper"], \
        "skills are numbered from 1, as on the page"
    # parameters (issue 21): set, shown, refused with the reason, taken away; an inserted skill takes some too
    assert intap(["graph", "set", "1", "depth", "0.02", *z]) == 0
    assert intap(["graph", "set", "1", "force", "5", *z]) == 2
    assert "skill 1 (Peg-in-hole): Peg-in-hole has no parameter 'force'; its parameters: depth, duration" \
        in capsys.readouterr().err
    assert intap(["graph", "insert", "3", "press", "--param", "force=15", "--param", "direction=0,0,-1", *z]) == 0
    capsys.readouterr()
    assert intap(["graph", "show", *z]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[1].endswith("depth=0.02") and rows[3].endswith("direction=0,0,-1 force=15"), rows
    for argv in (["set", "1", "depth", "none"], ["remove", "3"]):
        assert intap(["graph", *argv, *z]) == 0
    for argv in (["merge"], ["undo"], ["redo"], ["delete-from", "2"], ["remove", "1"], ["undo"], ["clear"]):
        assert intap(["graph", *argv, *z]) == 0, argv
    assert intap(["graph", "show", *z]) == 0
    assert "empty" in capsys.readouterr().out
    assert intap(["graph", "remove", "6", *z]) == 2
    err = capsys.readouterr().err
    assert err.startswith("intap: graph remove: there is no skill 6 (index 5; the graph is empty)"), err
    assert err.count("\n") == 1
    assert intap(["graph", "remove", "0", *z]) == 2
    assert "skills are numbered from 1" in capsys.readouterr().err
    assert intap(["graph", "relabel", "1", "dance", *z]) == 2
    assert "unknown skill 'dance'" in capsys.readouterr().err
    assert intap(["graph", "remove", "x", *z]) == 2
    assert "'x' is not a skill number" in capsys.readouterr().err


def test_cli_without_a_store_fails_in_one_line(zsettings, capsys):
    z = ["--connect", zsettings.connect[0], "--namespace", zsettings.namespace, "--timeout", "0.5"]
    assert intap(["graph", "show", *z]) == 2
    err = capsys.readouterr().err
    # nothing serves graph/current: said at once, with the likely causes (not "no reply within 0.5 s")
    assert "nothing answers graph/current (the query ended after" in err and err.count("\n") == 1, err


def test_service_with_an_unusable_db_fails_in_one_line(zsettings, tmp_path, capsys):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not sqlite" * 1000)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = intap(["graph-store", "--db", str(junk), "--connect", zsettings.connect[0]])
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("intap: cannot use") and "junk.db" in err and err.count("\n") == 1


def test_default_db_follows_intap_data(tmp_path):
    assert default_db({"INTAP_DATA": str(tmp_path)}) == tmp_path / "graph.db"
    assert str(default_db({})).endswith(".local/share/intap/graph.db")


def test_an_edit_on_an_old_view_is_refused_with_stale_rev(store, client, zsettings, capsys):
    """Two tablets see rev R; the first edits skill 1, so skill 2 of the second's view is not at index 1 any
    more: its edit with rev R is refused (`stale_rev`, both revs, what to do) and nothing stored changes. An
    edit without `rev` still applies (rev is optional); `intap graph --rev` sends it too."""
    for i, label in enumerate(["move", "press", "pick"]):
        edit(client, "insert", index=i, skill={"label": label, "t_start": i, "t_end": i + 1})
    with open_session(zsettings) as second:
        time.sleep(0.2)
        seen = call(second, keys.GRAPH_CURRENT)["rev"]
        assert call(client, keys.GRAPH_CURRENT)["rev"] == seen
        first = edit(client, "remove", index=0, rev=seen, id="tablet-1")
        assert first["changed"] and first["rev"] == seen + 1
        before = call(client, keys.GRAPH_CURRENT)
        for op, args in (("relabel", {"index": 1, "label": "slide"}), ("remove", {"index": 1}), ("clear", {}),
                         ("undo", {}), ("insert", {"index": 0, "skill": {"label": "user"}})):
            with pytest.raises(RemoteError) as e:
                edit(second, op, **args, rev=seen, id=f"tablet-2-{op}")
            assert e.value.code == "stale_rev", (op, e.value)
            assert e.value.message == (f"the graph changed meanwhile (rev {seen}, now {seen + 1}): reload and try "
                                       "again"), e.value.message
        assert call(second, keys.GRAPH_CURRENT) == before, "a refused edit changes nothing"
        assert labels(second) == ["press", "pick"]
        # the first tablet's retry (same key, a lost reply) is answered as the first time, not as stale
        assert edit(client, "remove", index=0, rev=seen, id="tablet-1") == first
        # a selector's rev is text, taken as a number; the edit on the current rev applies
        (reply,) = list(second.get(f"{keys.edit('relabel')}?index=1&label=Slide&rev={seen + 1}", timeout=5))
        assert reply.ok is not None and schema.unpack(reply.ok.payload.to_bytes())["rev"] == seen + 2
        assert edit(second, "relabel", index=0, label="move")["rev"] == seen + 3, "rev stays optional"
    assert health(client)["counters"]["refused.stale_rev"] == 5
    z = ["--connect", zsettings.connect[0], "--namespace", zsettings.namespace]
    capsys.readouterr()
    assert intap(["graph", "remove", "1", "--rev", str(seen), *z]) == 2
    assert f"rev {seen}, now {seen + 3}" in capsys.readouterr().err
    assert intap(["graph", "remove", "1", "--rev", str(seen + 3), *z]) == 0
    assert labels(client) == ["slide"]
