"""The pure task-graph model: each edit and its inverse, argument checks, samples; undo/redo properties."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.graph_store import graph as g
from services.graph_store import samples as smp
from shared import keys, schema

_ids = itertools.count()


def sk(label: str, t0: float, t1: float, data: tuple[str, ...] = (), demo: str = "d1") -> g.Skill:
    return g.Skill(f"s{next(_ids)}", label, t0, t1, demo, data)


@pytest.fixture
def graph() -> g.Graph:
    return (sk("move", 0, 1, ("a",)), sk("press", 1, 2, ("b",)), sk("press", 2, 3, ("c",)),
            sk("move", 3, 4, ("d",)), sk("pick", 4, 5), sk("pick", 5, 6, ("f",)), sk("move", 6, 7, ("g",)))


def undone(new: g.Graph, inverse: g.Splice) -> g.Graph:
    return inverse.apply(new)


def test_relabel_keeps_id_and_data_and_inverts(graph):
    new, inv = g.relabel(graph, 1, "slide")
    assert [s.label for s in new] == ["move", "slide", "press", "move", "pick", "pick", "move"]
    assert new[1].id == graph[1].id and new[1].data == ("b",)
    assert undone(new, inv) == graph
    assert inv.inverted().apply(graph) == new


def test_delete_from_remove_insert_clear(graph):
    new, inv = g.delete_from(graph, 3)
    assert new == graph[:3] and undone(new, inv) == graph
    new, inv = g.remove(graph, 0)
    assert new == graph[1:] and undone(new, inv) == graph
    s = sk("user", 9, 10)
    new, inv = g.insert(graph, 7, s)
    assert new == (*graph, s) and undone(new, inv) == graph
    new, inv = g.insert(graph, 0, s)
    assert new[0] is s and undone(new, inv) == graph
    new, inv = g.clear(graph)
    assert new == () and undone(new, inv) == graph


def test_merge_joins_runs_spans_and_data(graph):
    new, inv = g.merge(graph)
    assert [s.label for s in new] == ["move", "press", "move", "pick", "move"]
    press, pick = new[1], new[3]
    assert (press.id, press.t_start, press.t_end, press.data) == (graph[1].id, 1, 3, ("b", "c"))
    assert (pick.id, pick.t_start, pick.t_end, pick.data) == (graph[4].id, 4, 6, ("f",))
    assert new[0] is graph[0] and new[-1] is graph[-1]
    assert undone(new, inv) == graph
    again, nothing = g.merge(new)
    assert again == new and not nothing


def test_merge_of_a_single_run_and_at_the_ends():
    run = (sk("move", 0, 1, ("a",)), sk("move", 1, 2), sk("move", 2, 5, ("c",)))
    new, inv = g.merge(run)
    assert len(new) == 1 and (new[0].t_start, new[0].t_end, new[0].data) == (0, 5, ("a", "c"))
    assert undone(new, inv) == run
    tail = (sk("press", 0, 1), *run)
    new, inv = g.merge(tail)
    assert [s.label for s in new] == ["press", "move"] and undone(new, inv) == tail


def test_bad_indices_are_refused(graph):
    for op, args in [("relabel", {"index": 7, "label": "move"}), ("remove", {"index": 99}),
                     ("delete_from", {"index": 7}), ("insert", {"index": 8, "skill": {"label": "move"}})]:
        with pytest.raises(g.EditError) as e:
            g.apply_edit(graph, op, args)
        assert e.value.code == "bad_index", op
    with pytest.raises(g.EditError, match="empty"):
        g.remove((), 0)


@pytest.mark.parametrize("value", ["abc", -1, 2.5, True, None, "-1", "1.0", [1], ""])
def test_index_must_be_a_non_negative_integer(graph, value):
    with pytest.raises(g.EditError) as e:
        g.apply_edit(graph, "remove", {"index": value})
    assert e.value.code == "bad_request" and "index" in e.value.message


def test_index_from_a_selector_string(graph):
    """A selector's text becomes the number the schema takes (the service base does this for `?index=3`)."""
    new, _ = g.apply_edit(graph, "remove", {"index": schema.EDIT_ARGS["remove"].from_text("index", "3")})
    assert new == graph[:3] + graph[4:]


@pytest.mark.parametrize("op, args, code, words", [
    ("relabel", {"index": 0, "label": "dance"}, "unknown_label", "unknown skill"),
    ("relabel", {"index": 0, "label": "contact"}, "unknown_label", "unknown skill"),
    ("relabel", {"index": 0}, "bad_request", "missing field 'label'"),
    ("relabel", {"index": 0, "label": "move", "lable": "x"}, "bad_request", "unknown field(s) lable"),
    ("merge", {"index": 0}, "bad_request", "unknown field(s) index"),
    ("insert", {"index": 0}, "bad_request", "missing field 'skill'"),
    ("insert", {"index": 0, "skill": "move"}, "bad_request", "expected a map"),
    ("insert", {"index": 0, "skill": {}}, "bad_request", "missing field 'label'"),
    ("insert", {"index": 0, "skill": {"label": "move", "t_start": "x"}}, "bad_request", "t_start"),
    ("insert", {"index": 0, "skill": {"label": "move", "t_start": float("nan")}}, "bad_request", "finite"),
    ("insert", {"index": 0, "skill": {"label": "move", "t_start": -1.0}}, "bad_request", "outside"),
    ("insert", {"index": 0, "skill": {"label": "move", "t_start": 2, "t_end": 1}}, "bad_request", "before"),
    ("insert", {"index": 0, "skill": {"label": "move", "colour": 1}}, "bad_request", "colour"),
    ("insert", {"index": 0, "skill": {"label": "move", "demo_id": 3}}, "bad_request", "demo_id"),
    ("dance", {}, "unknown_op", "unknown edit 'dance'"),
])
def test_bad_arguments_say_what_is_wrong(graph, op, args, code, words):
    with pytest.raises(g.EditError) as e:
        g.apply_edit(graph, op, args)
    assert e.value.code == code and words in e.value.message


def test_insert_defaults_times_to_the_previous_end(graph):
    new, _ = g.apply_edit(graph, "insert", {"index": 2, "skill": {"label": "user"}})
    s = new[2]
    assert (s.label, s.t_start, s.t_end, s.demo_id, s.data) == ("user", 2, 2, g.MANUAL_DEMO, ())
    assert s.id not in {x.id for x in graph}
    new, _ = g.apply_edit(graph, "insert", {"index": 2, "skill": {"label": "user", "t_end": 2.5}})
    assert (new[2].t_start, new[2].t_end) == (2, 2.5)
    new, _ = g.apply_edit((), "insert", {"index": 0, "skill": {"label": "user"}})
    assert (new[0].t_start, new[0].t_end) == (0, 0)


def test_splice_refuses_a_graph_it_does_not_fit(graph):
    _, inv = g.relabel(graph, 1, "slide")
    with pytest.raises(g.EditError) as e:
        inv.apply(graph)  # it removes the relabelled skill, which the original graph does not hold
    assert e.value.code == "conflict"


def test_rows_round_trip(graph):
    sp = g.Splice(2, graph[2:4], graph[:1])
    assert g.Splice.from_row(sp.to_row()) == sp
    msg = g.graph_msg(graph, 7)
    assert msg["rev"] == 7 and [s["index"] for s in msg["skills"]] == list(range(7))
    assert all(s["status"] == "final" for s in msg["skills"])


def test_parameters_are_checked_per_skill_stored_and_undone(graph):
    """Issue 21: a skill's parameters (shared.skills.PARAMETERS) are set by hand, checked against the skill's
    own list and ranges, kept through rows, and an edit like any other (its inverse restores the old ones)."""
    new, inverse = g.apply_edit(graph, "set", {"index": 1, "name": "force", "value": "15"})
    assert new[1].params == (("force", 15.0),) and new[1].id == graph[1].id and new[1].data == graph[1].data
    assert undone(new, inverse) == graph
    new, _ = g.apply_edit(new, "set", {"index": 1, "name": "direction", "value": [0, 0, -2]})
    assert dict(new[1].params)["direction"] == (0.0, 0.0, -1.0), "a direction is normalised"
    assert g.Skill.from_row(new[1].to_row()) == new[1]
    assert g.graph_msg(new, 3)["skills"][1]["params"] == {"direction": [0.0, 0.0, -1.0], "force": 15.0}
    for args, words in (({"name": "force", "value": 100}, "force 100 N is outside 0.5..40 N"),
                        ({"name": "speed", "value": 1}, "Press has no parameter 'speed'"),
                        ({"name": "target", "value": "abc"}, r"must be a number, \[x, y, z\] or null"),
                        ({"name": "direction", "value": [0, 0, 0]}, "must not be zero")):
        with pytest.raises(g.EditError, match=words) as e:
            g.apply_edit(new, "set", {"index": 1, **args})
        assert e.value.code == "bad_value"
    cleared, _ = g.apply_edit(new, "set", {"index": 1, "name": "force", "value": None})
    assert dict(cleared[1].params) == {"direction": (0.0, 0.0, -1.0)}
    relabelled, _ = g.apply_edit(new, "relabel", {"index": 1, "label": "slide"})
    assert relabelled[1].params == (("force", 15.0),), "Slide takes a force, not a direction"
    inserted, _ = g.apply_edit(graph, "insert", {"index": 0, "skill": {"label": "Move",
                                                                       "params": {"target": "0.4,0,0.3"}}})
    assert inserted[0].params == (("target", (0.4, 0.0, 0.3)),) and inserted[0].data == ()


# ---- property: random edit sequences, undo all, redo all -----------------------------------------------
LABELS = ("move", "press", "pick")
skills_st = st.lists(st.tuples(st.sampled_from(LABELS), st.booleans()), max_size=8).map(
    lambda items: tuple(sk(lab, i, i + 1, (f"b{i}",) if has else ()) for i, (lab, has) in enumerate(items)))
index_st = st.one_of(st.integers(-1, 9), st.integers(0, 9).map(str), st.just("abc"))
edit_st = st.one_of(
    st.tuples(st.just("relabel"),
              st.fixed_dictionaries({"index": index_st, "label": st.sampled_from(LABELS)})),
    st.tuples(st.sampled_from(["delete_from", "remove"]), st.fixed_dictionaries({"index": index_st})),
    st.tuples(st.sampled_from(["merge", "clear"]), st.just({})),
    st.tuples(st.just("insert"), st.fixed_dictionaries(
        {"index": index_st, "skill": st.fixed_dictionaries({"label": st.sampled_from(LABELS)})})),
    st.tuples(st.just("set"), st.fixed_dictionaries(
        {"index": index_st, "name": st.sampled_from(["force", "duration", "target", "depth"]),
         "value": st.one_of(st.none(), st.floats(-5, 50), st.just([0.4, 0.0, 0.3]), st.just("1.5"))})),
)


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(start=skills_st, edits=st.lists(edit_st, max_size=15))
def test_undo_all_restores_the_original_and_redo_all_the_final(start, edits):
    graph, changes = start, []
    for op, args in edits:
        try:
            new, inverse = g.apply_edit(graph, op, args)
        except g.EditError:
            continue
        if inverse:
            changes.append(inverse)
        assert len({s.id for s in new}) == len(new)
        graph = new
    final = graph
    for inverse in reversed(changes):
        graph = inverse.apply(graph)
    assert graph == start
    for inverse in changes:
        graph = inverse.inverted().apply(graph)
    assert graph == final


@settings(max_examples=200, deadline=None)
@given(start=skills_st)
def test_merge_leaves_no_neighbours_with_one_label_and_keeps_all_data(start):
    new, _ = g.merge(start)
    assert all(a.label != b.label for a, b in zip(new, new[1:], strict=False))
    assert [b for s in new for b in s.data] == [b for s in start for b in s.data]
    if start:
        assert new[0].t_start == start[0].t_start and new[-1].t_end == start[-1].t_end


# ---- samples ---------------------------------------------------------------------------------------------
def demo_buffer(n: int = 101, rate: float = 100.0) -> smp.DemoBuffer:
    buf = smp.DemoBuffer("d1", 0.0, tool={"name": "gripper", "mass": 1.0, "com": [0, 0, 0.1]})
    for i in range(n):
        t = i / rate
        buf.offer(keys.ROBOT_FT, {"t": t, "f": [i, 0, 1], "tau": [0, 0, i]})
        buf.offer(keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        if i % 10 == 0:
            buf.offer(keys.ROBOT_GRIPPER, {"t": t, "width": 1.0, "status": -1})
        if i == 50:
            buf.offer(keys.ROBOT_TOOL, {"t": t, "name": "pen", "mass": 0.2, "com": [0, 0, 0.05], "_key": "x"})
    return buf


def test_buffer_keeps_the_recorded_window_in_any_arrival_order():
    buf = smp.DemoBuffer("d1", 1.0)
    ft = [{"t": t, "f": [t, 0, 0], "tau": [0, 0, 0]} for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)]
    assert [buf.offer(keys.ROBOT_FT, m) for m in ft[:3]] == ["outside", None, None]
    buf.close(2.0)  # the end of the recording overtook the samples up to 2.0
    assert not buf.complete(2.0)
    assert [buf.offer(keys.ROBOT_FT, m) for m in ft[3:]] == [None, "outside", "outside"]
    assert buf.complete(2.0) and not buf.complete(3.5)
    assert buf.recording().ft_t.tolist() == [1.0, 1.5, 2.0]
    full = smp.DemoBuffer("d2", 0.0, max_samples=2)
    assert [full.offer(keys.ROBOT_FT, m) for m in ft[:3]] == [None, None, "full"]


def test_buffer_slices_and_tools():
    buf = demo_buffer()
    rec = buf.recording()
    assert rec.ft.shape == (101, 6) and rec.pose.shape == (101, 7) and rec.grip.shape == (11, 2)
    a = smp.slice_samples(rec, 0.2, 0.5)
    assert a.ft_t[0] == pytest.approx(0.2) and a.ft_t[-1] == pytest.approx(0.5) and len(a.ft_t) == 31
    assert a.ft[:, 0].tolist() == list(range(20, 51)) and len(a.grip_t) == 4
    assert a.tools[0][1]["name"] == "gripper"
    assert smp.slice_samples(rec, 0.6, 0.8).tools[0][1] == {"name": "pen", "mass": 0.2, "com": [0, 0, 0.05]}
    empty = smp.slice_samples(rec, 5, 6)
    assert len(empty.ft_t) == 0 and empty.ft.shape == (0, 6)


def test_join_drops_the_shared_boundary_sample_and_blobs_round_trip():
    rec = demo_buffer().recording()
    a, b = smp.slice_samples(rec, 0.0, 0.5), smp.slice_samples(rec, 0.5, 1.0)
    joined = smp.join_samples([a, b])
    np.testing.assert_array_equal(joined.ft_t, rec.ft_t)
    np.testing.assert_array_equal(joined.pose, rec.pose)
    np.testing.assert_array_equal(joined.grip, rec.grip)
    back = smp.from_blobs(smp.to_blobs(joined), joined.tools[0][1])
    for name in smp.COLUMNS:
        np.testing.assert_array_equal(getattr(back, name), getattr(joined, name))
    msg = smp.samples_msg(back)
    assert len(msg["ft"]) == 101 and len(msg["ft"][0]) == 6 and msg["tool"]["name"] == "gripper"
    none = smp.samples_msg(None)
    assert none["ft_t"] == [] and none["tool"] is None
