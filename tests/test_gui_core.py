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
    ('{"op": "relabel", "index": -1, "label": "move", "rev": 1, "id": "k"}', "skill position"),
    ('{"op": "relabel", "index": true, "label": "move", "rev": 1, "id": "k"}', "skill position"),
    ('{"op": "relabel", "index": 1, "label": "dance", "rev": 1, "id": "k"}', "must be one of"),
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


def test_errors_in_words():
    assert core.say("no_reply", "no reply on graph/edit/undo", "graph-store") == \
        "The task store is not answering. Is it running?"
    assert core.say("nothing_to_undo", "there is nothing to undo", "graph-store") == "There is nothing to undo."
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
