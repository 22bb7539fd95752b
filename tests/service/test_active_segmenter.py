"""Active learning on the segmenter side: calibrated contact scores (offline, online, over Zenoh), the
incremental refit of the segment SVM and the online update from `graph/labelled`."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
import zenoh

from services.segmenter import active
from services.segmenter.core import segment_recording, truth_segments
from services.segmenter.model import SegmentationModel, load_model, save_model
from services.segmenter.online import OnlineSegmenter
from services.segmenter.service import DEFAULT_MODEL, SegmenterService, SegmenterSettings
from services.sensor_sim.simulate import simulate
from shared import keys, schema
from shared.recording import Recording
from shared.service import call
from shared.session import open_session
from shared.skills import CONTACT_SKILLS
from tests.conftest import serving, wait_for

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")


@pytest.fixture(scope="module")
def model() -> SegmentationModel:
    return load_model(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def demos() -> list[Recording]:
    """Simulated demonstrations (the project's own simulator), with contact skills of several kinds."""
    return [simulate("assembly", seed=11), simulate("thesis-sequence", seed=12), simulate("stamping", seed=13)]


def _contact_skills(seg) -> list[tuple[Any, dict[str, float]]]:
    return [(s, sc) for s, sc in zip(seg.combined, seg.scores, strict=True) if sc is not None]


@pytest.mark.slow
def test_every_contact_skill_has_normalised_scores_offline_and_online(model, demos) -> None:
    agree = []
    for rec in demos:
        offline = segment_recording(rec, model)
        assert len(offline.scores) == len(offline.combined)
        contact = _contact_skills(offline)
        assert contact, offline.skills()
        for s, sc in contact:
            assert s.label in CONTACT_SKILLS
            assert set(sc) == set(CONTACT_SKILLS) & set(model.segment.classes)
            assert all(0.0 <= v <= 1.0 for v in sc.values())
            assert sum(sc.values()) == pytest.approx(1.0, abs=1e-9)
        for sk, s in zip(offline.skills(), offline.combined, strict=True):
            assert ("scores" in sk) == (s.label in CONTACT_SKILLS)
            if "scores" in sk:
                assert sk["score"] == max(sk["scores"].values())
                assert schema.validate(keys.GRAPH_FINAL, {"demo_id": "d", "skills": [
                    {"index": 0, "id": "d/0", "label": sk["label"], "t_start": sk["start"], "t_end": sk["end"],
                     "status": "final", "demo_id": "d", "score": sk["score"], "scores": sk["scores"]}]})
        agree += [max(sc, key=sc.get) == s.label for s, sc in contact]
    # the scores' best label is mostly the label the combination chose (both from the segment SVM; the
    # combination adds the window SVM's evidence, and a merged short segment keeps its neighbour's label)
    assert np.mean(agree) >= 0.75, agree
    # online: the same final result, scores included
    rec = demos[0]
    online = OnlineSegmenter(model, has_gripper=rec.has_gripper)
    for key, t, msg in rec.messages():
        online.push(key, msg, t)
    final = online.finish()
    offline = segment_recording(rec, model)
    assert final.combined == offline.combined
    assert final.skills() == offline.skills()


@pytest.mark.slow
def test_an_empty_gripper_scores_no_peg_in_hole(model, demos) -> None:
    """The assembly's Slide is done holding the glue stick, its last Press with the gripper empty (after
    the part's Place): Peg-in-hole inserts a held object, so the Press scores it 0, offline and online."""
    rec = demos[0]
    offline = segment_recording(rec, model)
    online = OnlineSegmenter(model, has_gripper=rec.has_gripper)
    for key, t, msg in rec.messages():
        online.push(key, msg, t)
    final = online.finish()
    for seg in (offline, final):
        contact = _contact_skills(seg)
        assert [s.label for s, _ in contact][-1] == "press", seg.skills()
        held, empty = contact[0][1], contact[-1][1]
        assert held["peg_in_hole"] > 0.0 and empty["peg_in_hole"] == 0.0, (held, empty)
        assert sum(empty.values()) == pytest.approx(1.0, abs=1e-9)


def test_calibration_and_margin_rule() -> None:
    classes = ("contour", "move", "press", "slide")
    n_pairs = 6
    even = np.zeros((1, n_pairs))
    names, p = active.calibrated(even, classes)
    assert names == ["contour", "press", "slide"]
    np.testing.assert_allclose(p, 1 / 3)
    # contour beats press and slide clearly: pairs (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
    sure = np.array([[0.0, 3.0, 3.0, 0.0, 0.0, 0.0]])
    _, p = active.calibrated(sure, classes)
    assert p[0, 0] > 0.9 and p.sum() == pytest.approx(1.0)
    assert not active.is_ambiguous(dict(zip(names, p[0], strict=True)))
    close = np.array([[0.0, 0.05, 3.0, 0.0, 0.0, 3.0]])  # contour and press against slide, a tie between them
    _, p = active.calibrated(close, classes)
    sc = dict(zip(names, p[0], strict=True))
    assert active.margin(sc) < 0.1 and active.is_ambiguous(sc)
    with pytest.raises(ValueError, match="one-vs-one"):
        active.calibrated(np.zeros((1, 3)), classes)
    with pytest.raises(ValueError, match="no contact skill"):
        active.calibrated(np.zeros((1, 1)), ("move", "pick"))
    # a fitted temperature: sharper for well separated decisions
    rng = np.random.default_rng(0)
    dec = rng.normal(0, 0.3, (200, n_pairs)) + np.array([0, 2.0, 2.0, 0, 0, 0])
    t = active.fit_temperature(dec, classes, ["contour"] * 200)
    assert 0.02 <= t < active.fit_temperature(dec, classes, ["contour"] * 150 + ["press"] * 50)


def _features(rec: Recording, model: SegmentationModel, spans: list[tuple[float, float]]) -> np.ndarray:
    x, _ = active.span_examples([active.SpanLabel("d", "press", a, b, rec) for a, b in spans], model.variant,
                                jitter=False)
    return x


@pytest.mark.slow
def test_refit_on_support_vectors_is_the_same_svm_and_an_answer_moves_it(model, demos, tmp_path) -> None:
    svm = model.segment
    rec = demos[1]
    seg = segment_recording(rec, model)
    contact = _contact_skills(seg)
    spans = [(seg.time(s.start), seg.time(s.end)) for s, _ in contact]
    x = _features(rec, model, spans)
    same = svm.refit_with(np.zeros((0, svm.sv.shape[1])), np.zeros(0, str))
    assert same.classes == svm.classes and same.C == svm.C
    np.testing.assert_allclose(same.ovo(x), svm.ovo(x), atol=0.02)
    assert np.array_equal(same.predict(x), svm.predict(x))

    # the answer: the contact skill the model is least sure of is the runner-up label
    k = int(np.argmin([active.margin(sc) for _, sc in contact]))
    s, sc = contact[k]
    runner_up = sorted(sc, key=sc.get)[-2]
    answer = active.SpanLabel("d1", runner_up, spans[k][0], spans[k][1], rec)
    learnt = active.learn(model, [answer])
    assert learnt.window is model.window
    assert learnt.info["online_updates"] == 1 and learnt.info["online_examples"] == 3
    names, before = active.calibrated(svm.ovo(x[k:k + 1]), svm.classes)
    _, after = active.calibrated(learnt.segment.ovo(x[k:k + 1]), learnt.segment.classes)
    j = names.index(runner_up)
    assert after[0, j] > before[0, j] + 0.1, (runner_up, before, after)
    # the same answer given twice (the confusion answered again) wins the label
    twice = active.learn(model, [answer, answer])
    _, again = active.calibrated(twice.segment.ovo(x[k:k + 1]), twice.segment.classes)
    assert again[0, j] > after[0, j], (runner_up, after, again)
    assert twice.segment.classes[twice.segment.predict(x[k:k + 1])[0]] == runner_up

    # held out: the other demonstrations keep (nearly all) their labels, and the truth is not lost
    for other in (demos[0], demos[2]):
        a, b = segment_recording(other, model), segment_recording(other, learnt)
        truth = truth_segments(other, a.t0, a.n)
        agree_a = np.mean([any(t.label == s.label and min(t.end, s.end) - max(t.start, s.start) > 0 for t in truth)
                           for s in a.combined])
        agree_b = np.mean([any(t.label == s.label and min(t.end, s.end) - max(t.start, s.start) > 0 for t in truth)
                           for s in b.combined])
        assert agree_b >= agree_a - 0.15, (a.skills(), b.skills())

    # the update survives the model file, which keeps C (and loads without pickle)
    again = load_model(save_model(learnt, tmp_path / "learnt.npz"))
    assert again.segment.C == svm.C and again.info["online_updates"] == 1
    np.testing.assert_allclose(again.segment.ovo(x), learnt.segment.ovo(x))
    with pytest.raises(ValueError, match="Move or contact skill"):
        active.learn(model, [active.SpanLabel("d1", "pick", spans[k][0], spans[k][1], rec)])
    with pytest.raises(ValueError, match="holds no sample"):
        active.learn(model, [active.SpanLabel("d1", "press", 1e6, 1e6 + 1, rec)])


@pytest.mark.slow
def test_incremental_refit_is_close_to_the_full_refit(model, demos) -> None:
    x, y, _ = active.truth_contact_examples(demos, model.variant)
    order = np.random.default_rng(1).permutation(len(y))
    half = len(y) // 2
    gap = active.refit_gap(x[order[:half]], y[order[:half]], x[order[half:]], y[order[half:]], x,
                           model.segment.C, model.segment.gamma)
    assert gap["label_disagreement"] <= 0.1, gap
    assert gap["mean_decision_difference"] < 0.2, gap


def _put(session, key: str, msg: dict[str, Any]) -> None:
    """Publish without dropping (Zenoh's default drops samples under congestion)."""
    session.put(key, schema.encode(key, msg), congestion_control=zenoh.CongestionControl.BLOCK)


def _publish_demo(session, rec: Recording, demo_id: str) -> None:
    """A recorded demonstration as the cell publishes it: teach/state, the robot streams, teach/state."""
    _put(session, keys.TEACH_STATE, {"t": rec.t0, "recording": True, "demo_id": demo_id})
    time.sleep(0.3)
    for i, (key, _, msg) in enumerate(rec.messages()):
        if key in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL):
            _put(session, key, msg)
            if i % 500 == 0:
                time.sleep(0.01)
    time.sleep(0.3)
    _put(session, keys.TEACH_STATE, {"t": rec.t1, "recording": False, "demo_id": demo_id})


@pytest.mark.slow
def test_service_publishes_scores_and_learns_from_labelled(zsettings, model, demos, tmp_path) -> None:
    rec = demos[2]
    finals: list[dict[str, Any]] = []
    learnt = tmp_path / "learnt.npz"
    config = SegmenterSettings(save_learnt=learnt)
    with serving(SegmenterService(zsettings, config, model=model)) as (svc,), open_session(zsettings) as s:
        sub = s.declare_subscriber(keys.GRAPH_FINAL, lambda x: finals.append(
            schema.decode(keys.GRAPH_FINAL, x.payload.to_bytes())))
        time.sleep(0.5)
        _publish_demo(s, rec, "demo-a")
        wait_for(lambda: finals, 60, "graph/final", every=0.1)
        skills = finals[0]["skills"]
        contact = [sk for sk in skills if sk["label"] in CONTACT_SKILLS]
        assert contact and all("scores" in sk and sk["score"] == max(sk["scores"].values()) for sk in contact)
        assert all("scores" not in sk for sk in skills if sk["label"] not in CONTACT_SKILLS)
        offline = segment_recording(rec, model).skills()
        assert [(sk["label"], sk["t_start"], sk["t_end"]) for sk in skills] == [
            (sk["label"], sk["start"], sk["end"]) for sk in offline]
        health = call(s, keys.service_health("segmenter"))
        assert health["model_updates"] == 0 and health["recent_demos"] == 1
        sk = min(contact, key=lambda x: active.margin(x["scores"]))
        other = sorted(sk["scores"], key=sk["scores"].get)[-2]
        labelled = {"question_id": "q1", "demo_id": "demo-a", "skill_id": sk["id"], "label": other,
                    "t_start": sk["t_start"], "t_end": sk["t_end"]}
        for msg in (labelled, labelled, {**labelled, "question_id": "q2", "demo_id": "unknown"}):
            _put(s, keys.GRAPH_LABELLED, msg)
        end = time.monotonic() + 20
        while time.monotonic() < end:
            health = call(s, keys.service_health("segmenter"))
            if health["counters"].get("labelled.unknown_demo"):
                break
            time.sleep(0.2)
        sub.undeclare()
    assert health["model_updates"] == 1 and health["examples_learnt"] == 3, health["counters"]  # the repeat: once
    assert health["counters"]["labelled.unknown_demo"] == 1
    saved = load_model(learnt)  # what was learnt survives a restart with --model learnt.npz
    assert saved.info["online_updates"] == 1
    np.testing.assert_array_equal(saved.segment.sv, svc.model.segment.sv)


@pytest.mark.slow
def test_an_answer_in_the_graph_store_updates_the_segmenter(zsettings, model, demos, tmp_path) -> None:
    """The whole loop over Zenoh: the segmenter's scores -> the store's label question -> an answer -> the
    store's graph/labelled -> the segmenter's segment SVM refitted."""
    from services.graph_store.ask import answer, wait_question
    from services.graph_store.service import GraphStoreService, StoreSettings
    rec = demos[0]
    store = GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db", ask_margin=1.01))  # ask always
    labelled: list[dict[str, Any]] = []
    with serving(store, SegmenterService(zsettings, model=model)), open_session(zsettings) as s:
        sub = s.declare_subscriber(keys.GRAPH_LABELLED, lambda x: labelled.append(
            schema.decode(keys.GRAPH_LABELLED, x.payload.to_bytes())))
        time.sleep(0.5)
        _publish_demo(s, rec, "demo-b")
        q = wait_question(s, kind="label", demo_id="demo-b", timeout=60)
        choice = q["options"][1]  # the runner-up: the answer corrects the segmenter
        assert answer(s, q["id"], choice)["ok"]
        end = time.monotonic() + 20
        health = call(s, keys.service_health("segmenter"))
        while health["model_updates"] < 1 and time.monotonic() < end:
            time.sleep(0.2)
            health = call(s, keys.service_health("segmenter"))
        sub.undeclare()
    assert [m["label"] for m in labelled] == [choice] and labelled[0]["demo_id"] == "demo-b"
    assert health["model_updates"] == 1 and health["examples_learnt"] == 3, health
