"""The SQLite graph store on real files: persistence, persistent undo/redo with data, idempotency, guards."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.graph_store import graph as g
from services.graph_store import samples as smp
from services.graph_store.store import GraphStore, StoreError
from shared import keys

DEMO = [{"label": "move", "t_start": 0.0, "t_end": 0.4}, {"label": "press", "t_start": 0.4, "t_end": 0.6},
        {"label": "press", "t_start": 0.6, "t_end": 1.0}]


def recorded(n: int = 101) -> smp.DemoBuffer:
    buf = smp.DemoBuffer("d1", 0.0, tool={"name": "gripper", "mass": 1.0, "com": [0, 0, 0.1]})
    for i in range(n):
        t = i / 100
        buf.offer(keys.ROBOT_FT, {"t": t, "f": [i, 0, 1], "tau": [0, 0, 0]})
        buf.offer(keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        buf.offer(keys.ROBOT_GRIPPER, {"t": t, "width": 0.5, "status": 0})
    return buf


@pytest.fixture
def store(tmp_path):
    s = GraphStore(tmp_path / "graph.db")
    yield s
    s.close()


def add_demo(store: GraphStore, demo: str = "d1") -> dict:
    rec = recorded().recording()
    return store.append_demo(demo, DEMO, [smp.slice_samples(rec, s["t_start"], s["t_end"]) for s in DEMO])


def state(store: GraphStore) -> tuple:
    samples = []
    for i in range(len(store.graph)):
        rec = store.samples(i)
        samples.append(None if rec is None else [getattr(rec, n).tolist() for n in smp.COLUMNS])
    return store.current(), samples


def test_everything_survives_reopening(tmp_path):
    path = tmp_path / "sub" / "graph.db"
    s = GraphStore(path)
    add_demo(s)
    s.edit("relabel", {"index": 0, "label": "slide"})
    s.edit("insert", {"index": 3, "skill": {"label": "user", "t_start": 1.0, "t_end": 2.0}})
    s.edit("undo", {})
    before, can = state(s), (s.can_undo(), s.can_redo())
    s.close()
    s = GraphStore(path)
    assert state(s) == before and (s.can_undo(), s.can_redo()) == can == (True, True)
    assert s.edit("redo", {})["rev"] == before[0]["rev"] + 1
    assert s.graph[3].label == "user"
    s.close()


def test_demo_samples_are_stored_per_skill(store):
    assert not store.appended("d1")
    first = add_demo(store)
    assert store.appended("d1")
    assert [x.label for x in store.graph] == ["move", "press", "press"]
    assert all(x.demo_id == "d1" and len(x.data) == 1 for x in store.graph)
    press = store.samples(1)
    assert press.ft_t[0] == pytest.approx(0.4) and press.ft_t[-1] == pytest.approx(0.6)
    assert press.ft[:, 0].tolist() == list(range(40, 61)) and press.tools[0][1]["name"] == "gripper"
    assert store.append_demo("d1", DEMO, [None] * 3) == first  # the same demonstration again
    assert len(store.graph) == 3 and store.rev == 1


def test_merge_joins_data_and_undo_of_merge_and_clear_restores_it(store):
    add_demo(store)
    original = state(store)
    store.edit("merge", {})
    assert [x.label for x in store.graph] == ["move", "press"]
    press = store.samples(1)
    np.testing.assert_allclose(press.ft_t, np.arange(40, 101) / 100)
    assert (store.graph[1].t_start, store.graph[1].t_end) == (0.4, 1.0)
    store.edit("clear", {})
    assert store.graph == ()
    store.edit("undo", {})
    store.edit("undo", {})
    now = state(store)
    assert now[1] == original[1] and now[0]["skills"] == original[0]["skills"]
    assert now[0]["rev"] == original[0]["rev"] + 4


def test_hand_inserted_skill_has_no_data(store):
    store.edit("insert", {"index": 0, "skill": {"label": "user"}})
    assert store.samples(0) is None


def test_rev_counts_changes_and_no_op_edits_change_nothing(store):
    assert store.rev == 0
    assert store.edit("clear", {}) == {"ok": True, "rev": 0, "changed": False}
    add_demo(store)
    assert store.rev == 1
    assert store.edit("relabel", {"index": 0, "label": "move"})["changed"] is False
    assert store.edit("merge", {})["rev"] == 2
    assert store.edit("merge", {})["rev"] == 2
    for op in ("undo", "redo"):
        with pytest.raises(g.EditError) as e:
            store.edit(op, {"extra": 1})
        assert e.value.code == "bad_request"


def test_undo_redo_at_the_ends_and_a_new_edit_drops_the_redo_branch(store):
    with pytest.raises(g.EditError) as e:
        store.edit("undo", {})
    assert e.value.code == "nothing_to_undo"
    add_demo(store)
    store.edit("remove", {"index": 0})
    store.edit("undo", {})
    store.edit("relabel", {"index": 0, "label": "user"})
    with pytest.raises(g.EditError) as e:
        store.edit("redo", {})
    assert e.value.code == "nothing_to_redo"
    store.edit("undo", {})
    store.edit("undo", {})
    assert store.graph == ()
    assert not store.can_undo()


def test_idempotency_key_replays_the_first_reply(store):
    add_demo(store)
    first = store.edit("remove", {"index": 0, "id": "k1"})
    assert store.edit("remove", {"index": 0, "id": "k1"}) == first
    assert len(store.graph) == 2 and store.rev == first["rev"]
    with pytest.raises(g.EditError) as e:
        store.edit("remove", {"index": 1, "id": "k1"})
    assert e.value.code == "id_reused"
    with pytest.raises(g.EditError) as e:
        store.edit("remove", {"index": 0, "id": 5})
    assert e.value.code == "bad_request"
    undo = store.edit("undo", {"id": "u1"})
    assert store.edit("undo", {"id": "u1"}) == undo and len(store.graph) == 3


def test_refused_edits_change_nothing_stored(store, tmp_path):
    add_demo(store)
    before = state(store)
    for op, args in [("remove", {"index": 3}), ("relabel", {"index": 0, "label": "dance"}),
                     ("insert", {"index": "abc", "skill": {"label": "move"}}), ("nope", {})]:
        with pytest.raises(g.EditError):
            store.edit(op, args)
    assert state(store) == before
    store.close()
    again = GraphStore(tmp_path / "graph.db")
    try:
        assert state(again) == before
    finally:
        again.close()


def test_history_limit_and_unreferenced_blocks_are_dropped(tmp_path):
    s = GraphStore(tmp_path / "graph.db", history_limit=3)
    try:
        add_demo(s)
        s.edit("clear", {})
        s.edit("undo", {})
        s.edit("clear", {})  # the redo branch (nothing) goes; the blocks are still in the history
        assert s._db.execute("SELECT count(*) FROM skill_data").fetchone()[0] == 3
        for i in range(3):
            s.edit("insert", {"index": 0, "skill": {"label": "move", "t_start": i}})
        # only the 3 inserts are left in the history: no skill or step refers to the demo's blocks
        assert s._db.execute("SELECT count(*) FROM skill_data").fetchone()[0] == 0
        for _ in range(3):
            s.edit("undo", {})
        assert s.graph == () and not s.can_undo()
    finally:
        s.close()


def test_one_writer_and_bad_files_are_refused_clearly(tmp_path, store):
    with pytest.raises(StoreError, match="in use by another graph store"):
        GraphStore(store.path)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="cannot use"):
        GraphStore(junk)
    newer = tmp_path / "newer.db"
    with sqlite3.connect(newer) as db:
        db.execute("PRAGMA user_version=99")
    with pytest.raises(StoreError, match="schema 99"):
        GraphStore(newer)


def test_the_file_is_wal_with_full_sync(store):
    assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


EDITS = st.lists(st.one_of(
    st.tuples(st.just("relabel"), st.fixed_dictionaries(
        {"index": st.integers(0, 5), "label": st.sampled_from(["move", "press", "user"])})),
    st.tuples(st.sampled_from(["remove", "delete_from"]),
              st.fixed_dictionaries({"index": st.integers(0, 5)})),
    st.tuples(st.sampled_from(["merge", "clear"]), st.just({})),
    st.tuples(st.just("insert"), st.fixed_dictionaries(
        {"index": st.integers(0, 5), "skill": st.fixed_dictionaries({"label": st.just("press")})})),
), max_size=10)


@pytest.mark.slow
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=EDITS)
def test_stored_undo_all_and_redo_all(tmp_path_factory, edits):
    s = GraphStore(tmp_path_factory.mktemp("h") / "graph.db")
    try:
        add_demo(s)
        s.edit("undo", {})
        s.edit("redo", {})
        start = state(s)
        for op, args in edits:
            try:
                s.edit(op, args)
            except g.EditError:
                pass
        final = state(s)
        while s.can_undo():
            s.edit("undo", {})
        assert state(s)[1] == [] and s.graph == ()  # back before the demonstration
        s.edit("redo", {})
        assert state(s)[1] == start[1] and state(s)[0]["skills"] == start[0]["skills"]
        while s.can_redo():
            s.edit("redo", {})
        assert state(s)[1] == final[1] and state(s)[0]["skills"] == final[0]["skills"]
    finally:
        s.close()
