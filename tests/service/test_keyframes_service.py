"""The graph store's `graph/keyframes` (issue 24): the time-line view of a stored demonstration over real Zenoh,
from real SQLite; bad arguments get a clear error, are counted, and change nothing."""

from __future__ import annotations

import numpy as np
import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from shared import keys, schema
from shared.keyframes import keyframes
from shared.service import RemoteError, call
from tests.conftest import serving
from tests.timeline_demo import store_demo
from tests.unit.test_keyframes import recording

pytestmark = pytest.mark.slow


def l_shaped_with_a_grasp() -> tuple:
    """An L-shaped path (corner at t=1.0 s) with a grasp settling at t=1.5 s, as two Move skills."""
    leg = np.linspace(0, 0.2, 101)
    pos = np.concatenate([np.column_stack([leg, 0 * leg, 0 * leg]),
                          np.column_stack([0 * leg[1:] + 0.2, leg[1:], 0 * leg[1:]])])
    status = np.concatenate([np.full(140, -1.0), np.zeros(10), np.ones(51)])
    rec = recording(pos, status=status)
    return rec, [{"label": "move", "t_start": 0.0, "t_end": 1.0}, {"label": "pick", "t_start": 1.0, "t_end": 2.0}]


@pytest.fixture
def store_with_demo(zsettings, tmp_path, client):
    rec, skills = l_shaped_with_a_grasp()
    store_demo(tmp_path / "g.db", rec, "d-l", skills)
    svc = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db"))
    with serving(svc):
        yield svc, client, rec


def test_the_keyframes_of_a_stored_demonstration_are_served_beside_its_skills(store_with_demo):
    svc, s, rec = store_with_demo
    reply = call(s, keys.GRAPH_KEYFRAMES)
    assert schema.KEYFRAMES_REPLY(reply) == reply
    assert reply["demo_id"] == "d-l" and reply["demos"] == ["d-l"] and reply["rev"] == svc.store.rev
    assert [(round(k["t"], 2), k["why"]) for k in reply["keyframes"]] == [
        (0.0, "start"), (1.0, "path"), (1.5, "gripper"), (2.0, "end")]
    assert reply["keyframes"][1]["p"] == pytest.approx([0.2, 0.0, 0.0])
    assert [(s["index"], s["label"]) for s in reply["skills"]] == [(0, "move"), (1, "pick")]
    assert (reply["position_tol"], reply["rotation_tol"]) == (0.01, 0.2)
    # the tolerance is a parameter: a path tolerance wider than the L keeps no corner
    wide = call(s, keys.GRAPH_KEYFRAMES, {"demo_id": "d-l", "position_tol": 0.3})
    assert [k["why"] for k in wide["keyframes"]] == ["start", "gripper", "end"]
    assert len(wide["keyframes"]) == len(keyframes(rec, 0.3))
    # as a selector, the way a person types it (numbers parsed for the number fields)
    assert len(call(s, f"{keys.GRAPH_KEYFRAMES}?position_tol=0.3")["keyframes"]) == 3
    assert svc.counters["queries.graph/keyframes"] == 3


@pytest.mark.parametrize("args, code, words", [
    ({"position_tol": 0}, "bad_request", "position_tol: 0 is outside [0.0001, 0.5]"),
    ({"rotation_tol": 4.0}, "bad_request", "rotation_tol: 4 is outside"),
    ({"position_tol": "wide"}, "bad_request", "position_tol: expected a number"),
    ({"tolerance": 0.01}, "bad_request", "unknown field(s) tolerance; accepted: demo_id, position_tol, rotation_tol"),
    ({"demo_id": "d-nope"}, "unknown_demo", "holds no skill of demonstration 'd-nope' (its demonstrations, the last "
                                            "5: d-l)"),
])
def test_bad_arguments_get_a_clear_error_and_are_counted(store_with_demo, args, code, words):
    svc, s, _ = store_with_demo
    rev = svc.store.rev
    with pytest.raises(RemoteError) as e:
        call(s, keys.GRAPH_KEYFRAMES, args)
    assert e.value.code == code and words in e.value.message, e.value.message
    assert svc.counters["query_errors.graph/keyframes"] == 1 and svc.counters[f"refused.{code}"] == 1
    assert svc.store.rev == rev and len(svc.store.graph) == 2  # nothing stored changed
    assert len(call(s, keys.GRAPH_KEYFRAMES)["keyframes"]) == 4  # and the next good query is answered


def test_an_empty_graph_and_a_skill_without_samples_say_what_to_do(zsettings, tmp_path, client):
    svc = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db"))
    with serving(svc):
        with pytest.raises(RemoteError) as e:
            call(client, keys.GRAPH_KEYFRAMES)
        assert e.value.code == "no_demo" and "teach one first" in e.value.message
        call(client, keys.edit("insert"), {"index": 0, "skill": {"label": "move"}})  # by hand: no samples
        with pytest.raises(RemoteError) as e:
            call(client, keys.GRAPH_KEYFRAMES)
        assert e.value.code == "no_samples" and "no path to take keyframes from" in e.value.message
        assert svc.counters["query_errors.graph/keyframes"] == 2
