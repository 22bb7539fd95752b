"""Active-learning questions without a network: the asking rules, the merge edit, answers in a real SQLite store
(one undoable edit, durable, withdrawn when void, surviving a reopen) and the labelled examples read back."""

from __future__ import annotations

import itertools
import sqlite3

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.graph_store import graph as g
from services.graph_store import questions as qs
from services.graph_store import samples as smp
from services.graph_store.answers import load_examples
from services.graph_store.store import GraphStore, StoreError
from shared import keys, schema

_ids = itertools.count()


def skills(*spec: tuple[str, float, dict | None]) -> list[dict]:
    """Skills in order from (label, duration, scores) with made-up ids and back-to-back times."""
    out, t = [], 0.0
    for label, dur, scores in spec:
        s = {"id": f"k{next(_ids)}", "label": label, "t_start": t, "t_end": t + dur}
        if scores is not None:
            s["scores"] = scores
        out.append(s)
        t += dur
    return out


#: the stamping demonstration with a forceful set-down, as the default model segments it (seed 7)
STAMPING = [("move", 4.2, None), ("pick", 0.56, None), ("move", 5.1, None), ("press", 2.06, None),
            ("move", 5.2, None), ("press", 1.68, None), ("move", 6.0, None), ("press", 0.9, None),
            ("place", 0.48, None), ("move", 5.9, None)]


def test_a_forceful_set_down_yields_one_merge_question_into_the_move_before():
    sk = skills(*STAMPING)
    asked = qs.ask(sk, "d1")
    assert [(q.kind, q.skill_id, q.into) for q in asked] == [("merge", sk[7]["id"], sk[6]["id"])]
    q = asked[0]
    assert q.options == ("merge", "keep") and q.text == "Was the short Press before Place meant? Merge it into Move?"
    assert (q.t_start, q.t_end) == (sk[7]["t_start"], sk[7]["t_end"])
    # the same demonstration set down gently: nothing to ask
    assert qs.ask(skills(*(s for i, s in enumerate(STAMPING) if i != 7)), "d1") == []


def test_merge_rules_short_press_beside_a_contact_skill():
    sk = skills(("move", 3, None), ("press", 0.7, None), ("slide", 2.5, None), ("move", 3, None),
                ("slide", 0.5, None), ("press", 1.3, None), ("move", 3, None))
    asked = qs.ask(sk, "d1")
    assert [(q.skill_id, q.into) for q in asked] == [(sk[1]["id"], sk[2]["id"]), (sk[5]["id"], sk[4]["id"])]
    assert asked[0].text == "Was the short Press before Slide meant? Merge it into Slide?"
    assert asked[1].text == "Was the short Press after Slide meant? Merge it into Slide?"
    # long enough to be meant, between moves, or with nothing before a Place: not asked
    assert qs.ask(skills(("move", 3, None), ("press", qs.SHORT_PRESS_S, None), ("slide", 2, None)), "d") == []
    assert qs.ask(skills(("move", 3, None), ("press", 0.5, None), ("move", 3, None)), "d") == []
    assert qs.ask(skills(("press", 0.5, None), ("place", 0.5, None)), "d") == []


def test_label_question_when_the_top_two_scores_are_close():
    close = {"slide": 0.46, "contour": 0.38, "press": 0.1, "move": 0.06}
    three = {"slide": 0.36, "contour": 0.32, "peg_in_hole": 0.2, "move": 0.12}
    sure = {"slide": 0.8, "contour": 0.1, "press": 0.1}
    sk = skills(("move", 3, None), ("slide", 3, close), ("move", 3, None), ("slide", 3, three),
                ("move", 3, None), ("slide", 3, sure), ("move", 3, {"move": 0.5, "slide": 0.5}))
    asked = qs.ask(sk, "d1")
    assert [(q.kind, q.skill_id, q.options) for q in asked] == [
        ("label", sk[1]["id"], ("slide", "contour")), ("label", sk[3]["id"], ("slide", "contour", "peg_in_hole"))]
    assert asked[0].scores == {"slide": 0.46, "contour": 0.38}
    assert asked[0].benefit == pytest.approx(0.54)
    assert asked[0].text == "Was this Slide or Contour? Slide 0.46, Contour 0.38"
    # a wider margin asks about the sure one too; bad scores are ignored, not trusted
    assert len(qs.ask(sk, "d1", margin=0.75)) == 3
    assert qs.ask(skills(("slide", 3, {"slide": float("nan"), "contour": 0.4, "bogus": 0.5})), "d") == []


def test_a_skill_unlike_the_training_data_is_asked_about_whatever_its_scores_margin():
    """The segmenter marks a contact skill `unknown` when its features lie far from every support vector: its
    scores then mean little (on real recordings the SVM gave every segment the same confident User), so the
    store asks what it was, offering the three best, before the sure-looking skills."""
    sure = {"user": 0.9, "slide": 0.06, "contour": 0.03, "press": 0.01}
    sk = skills(("move", 3, None), ("user", 3, sure), ("move", 3, None), ("user", 3, sure))
    sk[1].update(unknown=True, score=0.2)
    asked = qs.ask(sk, "d1")
    assert [(q.skill_id, q.options) for q in asked] == [(sk[1]["id"], ("user", "slide", "contour"))]
    assert asked[0].benefit == pytest.approx(0.8)
    assert asked[0].text == ("This part is unlike what the robot learnt from: was it User Interaction or Slide "
                             "or Contour?")
    assert qs.ask(sk, "d1", cap=0) == []


def test_one_question_per_skill_ranked_by_benefit_and_capped():
    # a short Press before a Slide whose own scores are close: one question, whether it was meant
    sk = skills(("press", 0.7, {"press": 0.4, "slide": 0.35, "contour": 0.25}), ("slide", 3, None))
    asked = qs.ask(sk, "d1")
    assert [q.kind for q in asked] == ["merge"] and asked[0].scores == {"merge": 0.6, "keep": 0.4}
    assert [q.kind for q in qs.ask(sk[:1], "d1")] == ["label"]  # alone, its kind is asked
    spec = [("move", 2, None)]
    for top in (0.5, 0.7, 0.55, 0.6, 0.45):
        spec += [("slide", 2, {"slide": top, "contour": top - 0.1}), ("move", 2, None)]
    sk = skills(*spec)
    asked = qs.ask(sk, "d1", cap=3)
    assert [q.skill_id for q in asked] == [sk[1]["id"], sk[5]["id"], sk[9]["id"]]  # 0.5, 0.55, 0.45; in time order
    assert qs.ask(sk, "d1", cap=0) == []


def test_merge_into_is_one_splice_with_an_exact_inverse():
    a, b, c, d, e = (g.Skill(f"m{i}", lab, i, i + 1, "d1", (f"b{i}",)) for i, lab in
                     enumerate(["move", "press", "place", "slide", "slide"]))
    graph = (a, b, c)
    new, inv = g.merge_into(graph, 1, 0)
    assert [(s.id, s.label, s.t_start, s.t_end, s.data) for s in new] == [
        ("m0", "move", 0, 2, ("b0", "b1")), ("m2", "place", 2, 3, ("b2",))]
    assert inv.apply(new) == graph and inv.inverted().apply(graph) == new
    # into the next skill, and the run of equal labels it joins merges with it
    graph = (a, b, d, e)
    new, inv = g.merge_into(graph, 1, 2)
    assert [(s.id, s.label, s.t_start, s.t_end, s.data) for s in new] == [
        ("m0", "move", 0, 1, ("b0",)), ("m3", "slide", 1, 5, ("b1", "b3", "b4"))]
    assert inv.apply(new) == graph
    with pytest.raises(g.EditError, match="not next to"):
        g.merge_into(graph, 0, 2)


@given(st.lists(st.sampled_from(["move", "press", "slide", "place"]), min_size=2, max_size=8), st.data())
def test_merge_into_property_inverse_and_blocks_kept(labels, data):
    graph = tuple(g.Skill(f"p{i}", lab, i, i + 1, "d1", (f"b{i}",)) for i, lab in enumerate(labels))
    index = data.draw(st.integers(0, len(graph) - 1))
    into = data.draw(st.sampled_from([j for j in (index - 1, index + 1) if 0 <= j < len(graph)]))
    new, inv = g.merge_into(graph, index, into)
    assert inv.apply(new) == graph and inv.inverted().apply(graph) == new
    assert [b for s in new for b in s.data] == [b for s in graph for b in s.data]
    assert len(new) < len(graph) and graph[index].id not in {s.id for s in new}
    merged = new[qs.index_of(new, graph[into].id)]
    assert merged.label == graph[into].label and merged.t_start <= graph[index].t_start < merged.t_end


# ---- answers in the SQLite store ------------------------------------------------------------------
def recorded(t1: float) -> smp.DemoBuffer:
    buf = smp.DemoBuffer("d1", 0.0, tool={"name": "gripper", "mass": 1.0, "com": [0, 0, 0.1]})
    for i in range(int(t1 * 50) + 1):
        t = i / 50
        buf.offer(keys.ROBOT_FT, {"t": t, "f": [i, 0, 1], "tau": [0, 0, 0]})
        buf.offer(keys.ROBOT_POSE, {"t": t, "p": [t, 0, 0], "q": [1, 0, 0, 0]})
        buf.offer(keys.ROBOT_GRIPPER, {"t": t, "width": 0.5, "status": 1})
    return buf


#: move, short press, place (the set-down), then an ambiguous slide
DEMO = [{"label": "move", "t_start": 0.0, "t_end": 3.0}, {"label": "press", "t_start": 3.0, "t_end": 3.8},
        {"label": "place", "t_start": 3.8, "t_end": 4.3}, {"label": "move", "t_start": 4.3, "t_end": 6.0},
        {"label": "slide", "t_start": 6.0, "t_end": 8.0, "scores": {"slide": 0.45, "contour": 0.4, "press": 0.15}},
        {"label": "move", "t_start": 8.0, "t_end": 10.0}]


def add_demo(store: GraphStore, demo: str = "d1") -> dict:
    rec = recorded(10.0).recording()
    parts = [smp.slice_samples(rec, s["t_start"], s["t_end"]) for s in DEMO]
    return store.append_demo(demo, DEMO, parts, lambda new: qs.ask(new, demo))


@pytest.fixture
def store(tmp_path):
    s = GraphStore(tmp_path / "graph.db")
    yield s
    s.close()


def by_kind(store: GraphStore) -> dict[str, dict]:
    return {q["kind"]: q for q in store.open_questions()}


def test_questions_are_stored_with_the_demonstration_and_published_once(store):
    add_demo(store)
    changes = store.take_changes()
    assert [(q["kind"], q["skill_index"], q["state"]) for q in changes] == [("merge", 1, "open"), ("label", 4, "open")]
    for q in changes:
        schema.validate(keys.GRAPH_QUESTIONS, q)
    assert store.take_changes() == []
    add_demo(store)  # the same demonstration again: not appended, nothing asked
    assert store.take_changes() == [] and len(store.open) == 2


def test_answering_merge_is_one_undoable_edit_and_a_stored_example(store, tmp_path):
    add_demo(store)
    q = by_kind(store)["merge"]
    rev = store.rev
    reply, labelled = store.answer(q["id"], {"choice": "merge"})
    assert reply["ok"] and reply["changed"] and reply["rev"] == rev + 1
    assert reply["question"]["state"] == "answered" and reply["question"]["choice"] == "merge"
    assert [s.label for s in store.graph] == ["move", "place", "move", "slide", "move"]
    merged = store.graph[0]
    assert labelled == {"question_id": q["id"], "demo_id": "d1", "skill_id": merged.id, "label": "move",
                        "t_start": 0.0, "t_end": 3.8, "kind": "merge", "choice": "merge"}
    schema.validate(keys.GRAPH_LABELLED, labelled)
    assert store.samples(0).ft_t[-1] == pytest.approx(3.8)
    store.edit("undo", {})  # one undo restores the press
    assert [s.label for s in store.graph] == [s["label"] for s in DEMO]
    # the answer stays stored; its example holds the whole demonstration's samples
    (ex,) = load_examples(tmp_path / "graph.db")
    assert (ex.demo_id, ex.label, ex.t_start, ex.t_end) == ("d1", "move", 0.0, 3.8)
    assert ex.recording.ft_t[0] == 0.0 and ex.recording.ft_t[-1] == pytest.approx(10.0)
    assert np.all(np.diff(ex.recording.ft_t) > 0) and len(ex.recording.ft_t) == 501
    assert ex.recording.meta["question_id"] == q["id"]


def test_answering_label_relabels_keep_confirms_and_a_repeat_is_idempotent(store, tmp_path):
    add_demo(store)
    questions = by_kind(store)
    reply, labelled = store.answer(questions["label"]["id"], {"choice": "contour", "id": "k1"})
    assert store.graph[4].label == "contour" and reply["changed"]
    assert (labelled["label"], labelled["t_start"], labelled["t_end"]) == ("contour", 6.0, 8.0)
    again, none = store.answer(questions["label"]["id"], {"choice": "contour", "id": "k1"})
    assert again == reply and none is None  # the same idempotency key: the first reply
    same, none = store.answer(questions["label"]["id"], {"choice": "contour"})
    assert same["ok"] and not same["changed"] and none is None and same["rev"] == store.rev
    rev = store.rev
    reply, labelled = store.answer(questions["merge"]["id"], {"choice": "keep"})
    assert not reply["changed"] and reply["rev"] == rev and store.graph[1].label == "press"
    assert (labelled["label"], labelled["skill_id"]) == ("press", store.graph[1].id)
    assert store.open == {}
    assert [(e.label, e.t_start) for e in load_examples(tmp_path / "graph.db")] == [("contour", 6.0), ("press", 3.0)]


def test_bad_answers_are_refused_and_change_nothing(store):
    add_demo(store)
    q = by_kind(store)
    before = (store.current(), store.open_questions(), store.rev)
    for qid, args, code in [("nope", {"choice": "merge"}, "unknown_question"),
                            (q["merge"]["id"], {"choice": "slide"}, "bad_choice"),
                            (q["label"]["id"], {"choice": "press"}, "bad_choice"),  # a label not offered
                            (q["label"]["id"], {}, "bad_request"),
                            (q["label"]["id"], {"choice": 3}, "bad_request"),
                            (q["label"]["id"], {"choice": "slide", "index": 2}, "bad_request")]:
        with pytest.raises(g.EditError) as e:
            store.answer(qid, args)
        assert e.value.code == code, (qid, args)
    assert (store.current(), store.open_questions(), store.rev) == before
    store.answer(q["merge"]["id"], {"choice": "keep"})
    with pytest.raises(g.EditError) as e:
        store.answer(q["merge"]["id"], {"choice": "merge"})
    assert e.value.code == "already_answered"


def test_a_question_whose_skill_is_edited_is_withdrawn(store):
    add_demo(store)
    q = by_kind(store)
    store.take_changes()
    store.edit("relabel", {"index": 4, "label": "contour"})  # the person answered it by editing
    assert [(c["id"], c["state"]) for c in store.take_changes()] == [(q["label"]["id"], "withdrawn")]
    store.edit("remove", {"index": 0})  # the merge's neighbour is gone
    changes = store.take_changes()
    assert [(c["id"], c["state"], c["skill_index"]) for c in changes] == [(q["merge"]["id"], "withdrawn", 0)]
    with pytest.raises(g.EditError) as e:
        store.answer(q["merge"]["id"], {"choice": "merge"})
    assert e.value.code == "withdrawn"


def test_undo_reopens_the_questions_its_edit_withdrew_and_redo_withdraws_them_again(tmp_path):
    path = tmp_path / "graph.db"
    store = GraphStore(path)
    add_demo(store)
    q = {k: v["id"] for k, v in by_kind(store).items()}
    store.take_changes()
    store.edit("relabel", {"index": 4, "label": "contour"})  # withdraws the label question
    store.edit("remove", {"index": 0})  # withdraws the merge question (its neighbour is gone)
    store.take_changes()
    store.edit("undo", {})  # the remove: its withdrawal is void, the relabel's stands
    assert [(c["id"], c["state"], c["skill_index"]) for c in store.take_changes()] == [(q["merge"], "open", 1)]
    assert list(store.open) == [q["merge"]]
    store.edit("redo", {})
    assert [(c["id"], c["state"]) for c in store.take_changes()] == [(q["merge"], "withdrawn")]
    store.edit("undo", {})
    store.edit("undo", {})
    assert sorted((c["id"], c["state"]) for c in store.take_changes()) == sorted(
        [(q["merge"], "open"), (q["label"], "open")])
    store.close()
    store = GraphStore(path)  # reopened questions are stored as open
    assert set(store.open) == set(q.values())
    reply, labelled = store.answer(q["label"], {"choice": "slide"})
    assert reply["ok"] and labelled["label"] == "slide"
    # undoing the append withdraws the demonstration's open question; redoing it brings the question back
    store.edit("undo", {})  # the answer's (unchanged) edit is no history entry: this undoes the append
    assert store.graph == () and store.open == {}
    store.edit("redo", {})
    assert list(store.open) == [q["merge"]]
    # a new edit after an undo drops the redo branch, and with it what that branch's undo withdrew
    store.edit("undo", {})
    store.edit("insert", {"index": 0, "skill": {"label": "move", "t_start": 0.0, "t_end": 1.0}})
    with pytest.raises(g.EditError):
        store.edit("redo", {})
    assert store.open == {}
    store.close()


def test_open_questions_and_answers_survive_reopening_and_an_old_file_gains_the_tables(tmp_path):
    path = tmp_path / "graph.db"
    s = GraphStore(path)
    add_demo(s)
    s.answer(by_kind(s)["label"]["id"], {"choice": "slide"})
    open_before = s.open_questions()
    s.close()
    s = GraphStore(path)
    assert s.open_questions() == open_before and [q["kind"] for q in open_before] == ["merge"]
    s.answer(open_before[0]["id"], {"choice": "merge"})
    s.close()
    assert [e.label for e in load_examples(path)] == ["slide", "move"]
    # a store file of schema 1 (no question tables): opened, upgraded, no examples
    old = tmp_path / "old.db"
    db = sqlite3.connect(old)
    db.executescript("CREATE TABLE skill_data (block TEXT PRIMARY KEY); PRAGMA user_version=1;")
    db.close()
    assert load_examples(old) == []
    GraphStore(old).close()
    assert load_examples(old) == []


def test_load_examples_refuses_what_is_not_a_store(tmp_path):
    with pytest.raises(StoreError, match="no such"):
        load_examples(tmp_path / "missing.db")
    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.close()
    with pytest.raises(StoreError, match="not a graph store"):
        load_examples(other)


def test_answer_blocks_outlive_the_skills_they_came_from(tmp_path):
    path = tmp_path / "graph.db"
    s = GraphStore(path, history_limit=1)
    add_demo(s)
    s.answer(by_kind(s)["merge"]["id"], {"choice": "keep"})
    s.edit("clear", {})
    s.edit("insert", {"index": 0, "skill": {"label": "move"}})  # the clear falls out of the history
    s.close()
    (ex,) = load_examples(path)
    assert len(ex.recording.ft_t) == 501
