"""The tablet page's pure logic: the graph view and its colours, page commands, errors in words, access checks."""

from __future__ import annotations

import json

import pytest

from services.gui import core
from services.gui.web import WebSettings, parse_origins
from shared.skills import COLOURS, SKILLS, STATUS_COLOURS, STATUSES


def skill(i: int, label: str, status: str = "final", demo: str = "d1") -> dict:
    return {"index": i, "id": f"{demo}-{i}", "label": label, "t_start": float(i), "t_end": i + 1.0,
            "status": status, "demo_id": demo}


def test_config_carries_the_shared_vocabulary_and_colours():
    cfg = core.page_config()
    assert cfg["skills"] == list(SKILLS)
    assert cfg["names"]["peg_in_hole"] == "Peg-in-hole"
    r, g, b = COLOURS["press"]
    assert cfg["colours"]["press"] == f"#{r:02x}{g:02x}{b:02x}"
    assert set(cfg["status_colours"]) == set(STATUS_COLOURS)
    json.dumps(cfg)


def test_preliminary_skills_are_appended_to_the_stored_graph_until_stored():
    st = core.GuiState()
    assert st.on_current({"rev": 3, "skills": [skill(0, "move"), skill(1, "pick")]})
    assert st.on_preliminary({"demo_id": "d2", "rev": 1, "skills": [skill(0, "move", "final", "d2"),
                                                                     skill(1, "press", "predicting", "d2")]})
    nodes = st.nodes()
    assert [n["name"] for n in nodes] == ["Move", "Pick", "Move", "Press"]
    assert [n["status"] for n in nodes] == ["final", "final", "final", "predicting"]
    assert [n["index"] for n in nodes] == [0, 1, 2, 3] and [n["stored"] for n in nodes] == [True, True, False, False]
    # an older revision of the same demonstration comes late: ignored
    assert not st.on_preliminary({"demo_id": "d2", "rev": 1, "skills": []})
    assert st.on_final({"demo_id": "d2", "skills": [skill(0, "move", "final", "d2"), skill(1, "press", "final", "d2")]})
    assert not st.on_preliminary({"demo_id": "d2", "rev": 9, "skills": []}), "final wins over preliminary"
    assert st.snapshot()["demo"] == {"demo_id": "d2", "final": True}
    # the store appended it: shown once, from the store
    stored = [skill(0, "move"), skill(1, "pick"), skill(2, "move", demo="d2"), skill(3, "press", demo="d2")]
    assert st.on_current({"rev": 4, "skills": stored})
    assert st.preliminary is None and len(st.nodes()) == 4
    assert not st.on_current({"rev": 3, "skills": []}), "an older graph/current is ignored"
    assert not st.on_preliminary({"demo_id": "d2", "rev": 10, "skills": [skill(0, "move", "final", "d2")]})


def test_a_final_without_skills_ends_the_preview():
    st = core.GuiState()
    st.on_current({"rev": 0, "skills": []})
    st.on_preliminary({"demo_id": "d1", "rev": 1, "skills": [skill(0, "move", "preliminary")]})
    assert st.on_final({"demo_id": "d1", "skills": []})
    assert st.nodes() == []


def test_the_executed_skill_is_red_only_while_running():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move"), skill(1, "press"), skill(2, "move")]})
    assert st.on_executor({"t": 1.0, "state": "running", "skill_index": 1, "label": "press"})
    assert [n["status"] for n in st.nodes()] == ["final", "executing", "final"]
    assert not st.on_executor({"t": 1.5, "state": "running", "skill_index": 1, "label": "press"})
    st.on_executor({"t": 2.0, "state": "done", "skill_index": 2})
    assert all(n["status"] == "final" for n in st.nodes())


def test_every_status_of_a_node_has_a_colour():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move")]})
    st.on_executor({"t": 1.0, "state": "running", "skill_index": 0})
    st.on_preliminary({"demo_id": "d9", "rev": 1,
                       "skills": [skill(i, "slide", s, "d9") for i, s in enumerate(STATUSES)]})
    assert {n["status"] for n in st.nodes()} == set(STATUS_COLOURS)


@pytest.mark.parametrize("text, why", [
    ("not json", "not JSON"),
    (b"\x00\x01", "binary"),
    ("[1, 2]", "JSON object"),
    ('{"op": "fly"}', "unknown op"),
    ('{"op": "relabel", "index": 1, "rev": 1, "id": "k"}', "missing field(s) label"),
    ('{"op": "relabel", "index": -1, "label": "move", "rev": 1, "id": "k"}', "relabel.index: -1 is outside"),
    ('{"op": "relabel", "index": true, "label": "move", "rev": 1, "id": "k"}', "expected an integer"),
    ('{"op": "relabel", "index": 1, "label": "dance", "rev": 1, "id": "k"}', "unknown skill 'dance'"),
    ('{"op": "undo", "id": ""}', "1..128"),
    ('{"op": "stop", "force": 1}', "unknown field(s) force"),
    ('{"op": "stop", "req": "7"}', "req"),
    ('{"op": "demonstrate", "scenario": "stamping", "seed": -3}', "integer"),
    ('{"op": "demonstrate", "scenario": "stamping", "forceful_setdown": 1.5}', "number 0..1"),
    ('{"op": "demonstrate", "scenario": "stamping", "forceful_setdown": "yes"}', "number 0..1"),
    ('{"op": "play"}', "missing field(s) rev"),
    ("{" * 100_000, "longer than"),
])
def test_bad_commands_say_what_is_wrong(text, why):
    with pytest.raises(core.CommandError, match=why.replace("(", r"\(").replace(")", r"\)")):
        core.parse_command(text)


def test_good_commands_parse():
    c = core.parse_command('{"op": "insert", "index": 2, "label": "press", "rev": 4, "id": "ab", "req": 9}')
    assert (c.op, c.args, c.req) == ("insert", {"index": 2, "label": "press", "rev": 4, "id": "ab"}, 9)
    assert core.parse_command('{"op": "play", "rev": 1, "from_index": null}').args == {"rev": 1, "from_index": None}
    assert core.parse_command('{"op": "demonstrate", "scenario": "stamping", "seed": 2, "forceful_setdown": 1}'
                              ).args == {"scenario": "stamping", "seed": 2, "forceful_setdown": 1.0}


def test_commands_must_fit_what_is_shown():
    st = core.GuiState()
    relabel = core.Command("relabel", {"index": 1, "label": "place", "rev": 2, "id": "k"})
    with pytest.raises(core.CommandError, match="not loaded"):
        core.check_command(st, relabel)
    st.on_current({"rev": 2, "skills": [skill(0, "move"), skill(1, "press")]})
    core.check_command(st, relabel)
    with pytest.raises(core.CommandError, match="changed meanwhile"):
        core.check_command(st, core.Command("relabel", {**relabel.args, "rev": 1}))
    st.on_preliminary({"demo_id": "d2", "rev": 1, "skills": [skill(0, "slide", "preliminary", "d2")]})
    with pytest.raises(core.CommandError, match="still being taught"):
        core.check_command(st, core.Command("remove", {"index": 2, "rev": 2, "id": "k"}))
    with pytest.raises(core.CommandError, match="no skill 9"):
        core.check_command(st, core.Command("remove", {"index": 8, "rev": 2, "id": "k"}))
    core.check_command(st, core.Command("insert", {"index": 2, "label": "move", "rev": 2, "id": "k"}))
    with pytest.raises(core.CommandError, match="start from"):
        core.check_command(st, core.Command("play", {"rev": 2, "from_index": 2}))
    with pytest.raises(core.CommandError, match="simulated cell"):
        core.check_command(st, core.Command("demonstrate", {"scenario": "stamping"}))
    empty = core.GuiState()
    empty.on_current({"rev": 0, "skills": []})
    with pytest.raises(core.CommandError, match="Teach the task first"):
        core.check_command(empty, core.Command("play", {"rev": 0}))
    # undo, redo and RELOAD may carry the rev shown (the store checks it too); without one they go as they are
    with pytest.raises(core.CommandError, match="changed meanwhile"):
        core.check_command(st, core.parse_command('{"op": "undo", "id": "k", "rev": 1}'))
    core.check_command(st, core.parse_command('{"op": "reload", "id": "k", "rev": 2}'))
    core.check_command(st, core.parse_command('{"op": "redo", "id": "k"}'))


def test_errors_in_words():
    assert core.say("no_reply", "no reply on graph/edit/undo", "graph-store") == \
        "The task store is not answering. Is it running?"
    assert core.say("nothing_to_undo", "there is nothing to undo", "graph-store") == "There is nothing to undo."
    assert "another tablet" in core.say("stale_rev", "the graph changed meanwhile (rev 3, now 4): reload and try "
                                                     "again", "graph-store")
    assert core.say("weird", "the gripper is on fire", "executor") == \
        "The robot program runner refused: The gripper is on fire"


def test_host_origin_and_token_checks():
    assert core.is_loopback("127.0.0.1") and core.is_loopback("[::1]") and core.is_loopback("localhost")
    assert not core.is_loopback("192.168.1.5") and not core.is_loopback("evil.example")
    assert core.check_host("127.0.0.1:8080", True) is None
    assert core.check_host("localhost:8080", True) is None
    assert core.check_host("[::1]:8080", True) is None
    assert "not this machine" in core.check_host("evil.example:8080", True)  # DNS rebinding
    assert core.check_host("tablet.lan:8080", False) is None
    assert core.check_origin("http://127.0.0.1:8080", "127.0.0.1:8080") is None
    assert "not allowed" in core.check_origin("http://evil.example", "127.0.0.1:8080")
    assert "not allowed" in core.check_origin("http://127.0.0.1:9999", "127.0.0.1:8080")
    assert core.check_origin(None, "127.0.0.1:8080") == "no Origin header"
    assert core.check_origin("http://hmi.lan", "10.0.0.2:8080", frozenset({"http://hmi.lan"})) is None
    assert core.check_token(None, None) and core.check_token("", "x")
    assert core.check_token("s3cret-token", "s3cret-token")
    assert not core.check_token("s3cret-token", "s3cret-tokeN") and not core.check_token("s3cret-token", None)


def test_web_settings_refuse_an_open_endpoint_without_a_token():
    WebSettings("127.0.0.1", 8080).check()
    with pytest.raises(ValueError, match="operator token"):
        WebSettings("0.0.0.0", 8080).check()
    with pytest.raises(ValueError, match="at least 8"):
        WebSettings("0.0.0.0", 8080, token="short").check()
    WebSettings("0.0.0.0", 8080, token="long-enough-token").check()
    assert parse_origins(["http://hmi.lan:8080/"]) == frozenset({"http://hmi.lan:8080"})
    with pytest.raises(ValueError, match="scheme://host"):
        parse_origins(["hmi.lan"])


def question(qid: str, kind: str, index: int, options: list[str], state: str = "open", demo: str = "d1",
             **extra) -> dict:
    return {"id": qid, "kind": kind, "skill_index": index, "skill_id": f"{demo}-{index}", "demo_id": demo,
            "options": options, "scores": extra.pop("scores", {}), "state": state, "text": extra.pop("text", ""),
            **extra}


def test_a_question_is_shown_beside_its_skill_with_named_scored_choices():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move"), skill(1, "slide"), skill(2, "press"), skill(3, "place")]})
    assert st.on_question(question("q1", "label", 1, ["slide", "contour"], scores={"slide": 0.52, "contour": 0.45},
                                   text="Was this Slide or Contour? Slide 0.52, Contour 0.45"))
    assert st.on_question(question("q2", "merge", 2, ["merge", "keep"], text="A short Press before Place: meant?"))
    assert not st.on_question(question("q1", "label", 1, ["slide", "contour"], scores={"slide": 0.52, "contour": 0.45},
                                       text="Was this Slide or Contour? Slide 0.52, Contour 0.45"))
    views = {q["id"]: q for q in st.snapshot()["questions"]}
    assert views["q1"] == {"id": "q1", "kind": "label", "node": 1, "text": "Is this Slide or Contour?", "choices": [
        {"choice": "slide", "name": "Slide", "score": 0.52}, {"choice": "contour", "name": "Contour", "score": 0.45}]}
    assert views["q2"]["node"] == 2 and views["q2"]["text"] == "A short Press before Place: meant?"
    assert [c["name"] for c in views["q2"]["choices"]] == ["Merge", "Keep"]
    assert all(c["score"] is None for c in views["q2"]["choices"])
    json.dumps(st.snapshot())


def test_a_question_finds_its_skill_by_id_first_then_by_index_within_its_demonstration():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move"), skill(1, "press")]})
    st.on_preliminary({"demo_id": "d2", "rev": 1, "skills": [skill(0, "slide", "final", "d2")]})
    # the id d2-0 is the running demonstration's first skill, shown third
    assert st.question_node(question("a", "label", 0, ["slide"], demo="d2")) == 2
    moved = {**question("b", "label", 1, ["press"]), "skill_id": "gone"}
    assert st.question_node(moved) == 1, "by index: a stored skill of the same demonstration"
    assert st.question_node({**moved, "demo_id": "other"}) is None
    assert st.question_node({**moved, "skill_index": 7}) is None
    st.on_question({**moved, "demo_id": "other"})
    assert st.snapshot()["questions"][0]["node"] is None  # drawn apart from the row: its skill is not shown


def test_answered_questions_disappear_for_good_and_withdrawn_ones_until_they_reopen():
    st = core.GuiState()
    q = question("q1", "label", 0, ["slide", "contour"])
    st.on_question(q)
    assert st.on_question({**q, "state": "answered"}) and st.questions == {}
    assert not st.on_question(q), "a late copy of the open question stays closed"
    st.on_question(question("q2", "merge", 0, ["merge", "keep"]))
    assert st.on_question(question("q2", "merge", 0, ["merge", "keep"], state="withdrawn"))
    assert not st.on_question(question("q3", "merge", 0, ["merge", "keep"], state="withdrawn"))
    # an undo of the edit that withdrew q2 opens it again: the page asks it again
    assert st.on_question(question("q2", "merge", 0, ["merge", "keep"])) and list(st.questions) == ["q2"]
    st.withdraw_question("q2")
    # the store's list of open questions replaces those shown (a page that starts late); bad items are skipped
    assert st.on_questions({"questions": [question("q4", "label", 0, ["press", "place"]), q, {"id": 3}]})
    assert list(st.questions) == ["q4"]
    assert st.on_questions({"questions": []}) and st.questions == {}
    with pytest.raises(ValueError, match="list 'questions'"):
        st.on_questions({"open": []})


@pytest.mark.parametrize("change, why", [
    ({"kind": "guess"}, "kind 'guess'"),
    ({"state": "maybe"}, "state 'maybe'"),
    ({"options": ["slide", "dance"]}, "options"),
    ({"options": []}, "options"),
    ({"skill_index": "1"}, "'skill_index' must be an integer"),
    ({"id": ""}, "1..128"),
    ({"scores": None}, "'scores' must be a map"),
])
def test_bad_questions_are_refused_with_the_reason(change, why):
    with pytest.raises(ValueError, match=why):
        core.GuiState().on_question({**question("q1", "label", 0, ["slide", "contour"]), **change})


def test_an_answer_must_be_one_of_the_choices_of_an_open_question():
    c = core.parse_command('{"op": "answer", "question": "q1", "choice": "contour", "id": "k1", "req": 3}')
    assert (c.op, c.args, c.req) == ("answer", {"question": "q1", "choice": "contour", "id": "k1"}, 3)
    with pytest.raises(core.CommandError, match="missing field"):
        core.parse_command('{"op": "answer", "question": "q1", "id": "k1"}')
    with pytest.raises(core.CommandError, match="answer.choice must be a string"):
        core.parse_command('{"op": "answer", "question": "q1", "choice": 2, "id": "k1"}')
    st = core.GuiState()
    with pytest.raises(core.CommandError, match="not asked any more"):
        core.check_command(st, c)
    st.on_question(question("q1", "label", 0, ["slide", "contour"]))
    core.check_command(st, c)
    with pytest.raises(core.CommandError, match="not one of the answers offered"):
        core.check_command(st, core.Command("answer", {"question": "q1", "choice": "press", "id": "k2"}))
    assert core.say("already_answered", "q1 was answered", "graph-store") == "This question was already answered."
    assert core.say("bad_choice", "press is not offered", "graph-store").endswith("press is not offered")


def test_a_demonstrations_warnings_are_shown_until_the_next_one_is_taught():
    st = core.GuiState()
    st.on_current({"rev": 0, "skills": []})
    gap = "robot/ft had a gap of 0.300 s after t=12.000 s, bridged by linear interpolation"
    assert st.on_final({"demo_id": "d1", "skills": [skill(0, "move", "final", "d1")], "warnings": [gap]})
    assert st.snapshot()["demo_warnings"] == {"demo_id": "d1", "warnings": [gap]}
    # stored: the preview goes, the warning stays; a repeated final of the same demonstration changes nothing
    assert st.on_current({"rev": 1, "skills": [skill(0, "move", demo="d1")]})
    assert not st.on_final({"demo_id": "d1", "skills": [skill(0, "move", "final", "d1")], "warnings": [gap]})
    assert st.snapshot()["demo_warnings"]["warnings"] == [gap]
    st.on_teach_state({"recording": False, "demo_id": "d1"})
    assert st.demo_warnings is not None, "the teaching of the same demonstration ending keeps them"
    assert st.on_teach_state({"recording": True, "demo_id": "d2"})
    assert st.snapshot()["demo_warnings"] is None, "the next demonstration clears them"
    assert st.on_final({"demo_id": "d2", "skills": [skill(0, "move", "final", "d2")]})
    assert st.demo_warnings is None


def test_a_runs_warnings_gather_and_stay_after_it_until_the_next_run():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move"), skill(1, "press")]})
    clamp = "skill 2 (Press): the demonstrated 200 N is held to the 48 N contact limit"
    assert st.on_executor({"t": 0.0, "state": "learning", "skill_index": 0, "warnings": [clamp]})
    assert not st.on_executor({"t": 0.1, "state": "learning", "skill_index": 0, "warnings": [clamp]}), "once"
    st.on_executor({"t": 1.0, "state": "running", "skill_index": 1, "warnings": ["another"]})
    st.on_executor({"t": 2.0, "state": "error", "skill_index": 1, "message": "the robot stopped answering"})
    snap = st.snapshot()
    assert snap["run_warnings"] == [clamp, "another"], "kept after the run"
    assert snap["executor"]["message"] == "the robot stopped answering"
    assert st.on_executor({"t": 3.0, "state": "learning", "skill_index": 0})
    assert st.snapshot()["run_warnings"] == [], "the next run starts without them"
    many = [f"w{i}" for i in range(40)]
    st.on_executor({"t": 4.0, "state": "running", "skill_index": 0, "warnings": many[:30]})
    st.on_executor({"t": 4.5, "state": "running", "skill_index": 0, "warnings": many[30:]})
    assert st.run_warnings == many[:core.MAX_RUN_WARNINGS]


def test_a_run_whose_executor_vanished_is_shown_failed_not_running():
    st = core.GuiState()
    st.on_current({"rev": 1, "skills": [skill(0, "move"), skill(1, "press")]})
    assert not st.executor_gone(), "nothing runs: nothing to say"
    st.on_executor({"t": 1.0, "state": "running", "skill_index": 1})
    assert st.executor_gone()
    assert st.executor["state"] == "error" and "runner is gone" in st.executor["message"]
    assert [n["status"] for n in st.nodes()] == ["final", "final"], "no skill shown as being done"
    assert not st.executor_gone()


def test_play_is_refused_while_a_run_is_under_way():
    st = core.GuiState()
    st.on_current({"rev": 2, "skills": [skill(0, "move"), skill(1, "press")]})
    play = core.Command("play", {"rev": 2})
    for state in ("learning", "running"):
        st.on_executor({"t": 1.0, "state": state, "skill_index": 0})
        with pytest.raises(core.CommandError, match="already running"):
            core.check_command(st, play)
    for state in ("done", "error", "idle"):
        st.on_executor({"t": 2.0, "state": state, "skill_index": 0})
        core.check_command(st, play)
