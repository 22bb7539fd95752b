"""The page and the store take exactly the same graph edits: property-based, over every op of `graph/edit/<op>`.

The page checks an edit before sending it (`services.gui.core.check_edit`, through `edit_request` from a page
command); the store checks it again before applying it (`GraphStore.edit` on a real SQLite file). Whatever
argument map is given, either both take it or both refuse it with the same code and the same words. The store
may further refuse an edit the page sent for what only the stored graph decides (an index past its end, a
parameter out of the label's range, nothing to undo, a stale `rev`): those codes are the graph's, not the
arguments'. Inputs: a valid map per op with one field replaced by a random value, one taken away or one added;
and random page commands (the page's own vocabulary: `insert` with a `label`, `reload` for `merge`).
`INTAP_FUZZ_EXAMPLES=N` runs N examples per test.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.graph_store import graph as g
from services.graph_store.store import GraphStore
from services.gui import core
from shared import schema

EXAMPLES = int(os.environ.get("INTAP_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize="INTAP_FUZZ_EXAMPLES" not in os.environ)

#: refusals that depend on the stored graph (its length, a skill's label, its history, its rev, the idempotency
#: keys used before), not on the form
GRAPH_CODES = {"bad_index", "bad_value", "nothing_to_undo", "nothing_to_redo", "stale_rev", "id_reused"}
#: one valid argument map per op
VALID: dict[str, dict[str, Any]] = {
    "relabel": {"index": 1, "label": "press"},
    "delete_from": {"index": 2},
    "remove": {"index": 1},
    "insert": {"index": 1, "skill": {"label": "move", "t_start": 0.5, "t_end": 1.0,
                                     "params": {"target": [0.4, 0, 0.3]}}},
    "set": {"index": 0, "name": "target", "value": "0.4,0,0.3"},
    "merge": {}, "clear": {}, "undo": {}, "redo": {},
}
assert set(VALID) == set(schema.EDIT_ARGS), "every op of the schema has a valid map here"

# values as the page, a selector or a generic client sends them: labels by id and by name, numbers as text
leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 200_000), st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from(["move", "Pick", "Open Gripper", "contact", "dance", "3", "15", "0.4,0,0.3", "[1,2,3]",
                     "null", "force", "target", "", "x" * 129]),
    st.lists(st.floats(-2, 2), min_size=3, max_size=3),
)
values = st.recursive(leaves, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.sampled_from(["label", "t_start", "t_end", "demo_id", "params", "colour", "force"]),
                    inner, max_size=4)), max_leaves=12)
FIELDS = st.sampled_from(["index", "label", "name", "value", "rev", "id", "skill", "lable", "all"])
KEYS = (f"key-{i}" for i in itertools.count())  # idempotency keys used once


@st.composite
def edit_maps(draw: Any) -> tuple[str, dict[str, Any]]:
    op = draw(st.sampled_from(sorted(VALID)))
    args = json.loads(json.dumps(VALID[op]))
    how = draw(st.sampled_from(["replace", "replace", "drop", "add", "skill", "keep", "keep"]))
    if how == "replace" and args:
        args[draw(st.sampled_from(sorted(args)))] = draw(values)
    elif how == "drop" and args:
        del args[draw(st.sampled_from(sorted(args)))]
    elif how == "add":
        args[draw(FIELDS)] = draw(values)
    elif how == "skill" and "skill" in args:
        args["skill"][draw(st.sampled_from(["label", "t_start", "t_end", "demo_id", "params", "colour"]))] = \
            draw(values)
    key = draw(st.sampled_from(["none", "new", "new", "any"]))
    if key != "none":
        args["id"] = next(KEYS) if key == "new" else draw(leaves)
    return op, args


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[GraphStore]:
    st_ = GraphStore(Path(tmp_path_factory.mktemp("edits")) / "graph.db")
    yield st_
    st_.close()


def seeded(store: GraphStore) -> None:
    """Three skills, so that most indices name one (a clear or delete of the last example is undone here)."""
    while len(store.graph) < 3:
        n = len(store.graph)
        store.edit("insert", {"index": n, "skill": {"label": ("move", "press", "pick")[n]}})


def outcome(check: Any) -> tuple[str, str] | None:
    try:
        check()
    except core.CommandError as e:
        return "page", str(e)
    except g.EditError as e:
        return e.code, e.message
    return None


@FUZZ
@given(edit_maps(), st.sampled_from(["none", "current", "old"]))
def test_the_page_and_the_store_take_the_same_argument_maps(store, op_args, rev):
    op, args = op_args
    seeded(store)
    if rev != "none" and "rev" not in args:
        args["rev"] = store.rev if rev == "current" else max(0, store.rev - 1)
    before = store.current()
    page = outcome(lambda: core.check_edit(op, dict(args)))
    refusal = outcome(lambda: store.edit(op, dict(args)))
    if page is not None:
        assert refusal is not None, f"the page refuses {op} {args!r} ({page[1]}) but the store applied it"
        code, message = refusal
        assert code not in GRAPH_CODES - {"bad_value"}, (op, args, refusal)
        assert message in page[1], f"{op} {args!r}: the page says {page[1]!r}, the store {message!r}"
        assert store.current() == before, "a refused edit changes nothing"
    elif refusal is not None:
        assert refusal[0] in GRAPH_CODES, f"the page takes {op} {args!r}, the store refuses its form: {refusal}"
        assert store.current() == before, "a refused edit changes nothing"


# ---- page commands as the page sends them (its vocabulary), through parse_command and edit_request -----
COMMAND_FIELDS = {op: core.COMMANDS[op] for op in core.EDIT_COMMANDS}


@st.composite
def page_commands(draw: Any) -> dict[str, Any]:
    op = draw(st.sampled_from(sorted(COMMAND_FIELDS)))
    required, optional = COMMAND_FIELDS[op]
    good = {"index": 0, "label": "Move", "rev": 0, "id": "k1", "name": "target", "value": [0.4, 0.0, 0.3]}
    msg: dict[str, Any] = {"op": op, **{f: good[f] for f in required}}
    for f in optional:
        if draw(st.booleans()):
            msg[f] = good[f]
    if draw(st.booleans()):
        msg[draw(st.sampled_from(sorted(msg.keys() - {"op"}) or ["id"]))] = draw(values)
    return msg


@FUZZ
@given(page_commands())
def test_what_the_page_sends_the_store_takes_in_form(store, msg):
    """A command the page accepts becomes an edit the store refuses, if at all, only for the stored graph."""
    seeded(store)
    try:
        op, args = core.edit_request(core.parse_command(json.dumps(msg)))
    except core.CommandError:
        return
    args.pop("rev", None)  # the page's rev is its view's: here the store's own history decides
    args["id"] = next(KEYS)  # each command a new one, as the page makes them
    refusal = outcome(lambda: store.edit(op, args))
    assert refusal is None or refusal[0] in GRAPH_CODES, (msg, args, refusal)


def test_the_page_sends_insert_and_reload_in_the_store_vocabulary():
    cmd = core.parse_command(json.dumps({"op": "insert", "index": 2, "label": "Open Gripper", "rev": 4, "id": "k"}))
    assert core.edit_request(cmd) == ("insert", {"index": 2, "skill": {"label": "open_gripper"}, "rev": 4,
                                                 "id": "k"})
    assert core.edit_request(core.Command("reload", {"id": "k", "rev": 4})) == ("merge", {"id": "k", "rev": 4})
    with pytest.raises(core.CommandError, match="undo.rev: expected an integer"):
        core.parse_command(json.dumps({"op": "undo", "id": "k", "rev": "4"}))
