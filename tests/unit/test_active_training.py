"""Learning from answers: `train_model(..., answers=...)` and `intap train --answers DB` with a real graph-store
database, and `intap active-curve` on a tiny simulated data set."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main
from services.graph_store import questions as qs
from services.graph_store import samples as smp
from services.graph_store.answers import load_examples
from services.graph_store.store import GraphStore
from services.segmenter import active
from services.segmenter.core import segment_recording
from services.segmenter.model import load_model
from services.segmenter.service import DEFAULT_MODEL
from services.segmenter.training import train_model
from services.sensor_sim.simulate import simulate
from shared.recording import Recording
from shared.recording_files import write_recording
from shared.skills import PEG_IN_HOLE, USER

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model"),
              # grid-search folds of three tiny demonstrations lack classes: sklearn says so, harmlessly
              pytest.mark.filterwarnings("ignore:y_pred contains classes not in y_true")]
GRID = {"svc__C": [10.0], "svc__gamma": [0.004]}  # one grid point: fast


@pytest.fixture(scope="module")
def recs() -> dict[str, list[Recording]]:
    """Training demonstrations without Peg-in-hole and User (stamping: Press; assembly: Slide, Press), and
    one demonstration that has them (the thesis's sequence) to answer questions on."""
    return {"train": [simulate("stamping", seed=31), simulate("assembly", seed=32)],
            "answer": [simulate("thesis-sequence", seed=33)]}


def _truth_answers(rec: Recording, labels: tuple[str, ...]) -> list[active.SpanLabel]:
    return [active.SpanLabel("answered", s["label"], s["t_start"], s["t_end"], rec) for s in rec.truth
            if s["label"] in labels]


def test_training_with_answers_learns_their_labels(recs) -> None:
    answers = _truth_answers(recs["answer"][0], (PEG_IN_HOLE, USER))
    assert {a.label for a in answers} == {PEG_IN_HOLE, USER}
    plain = train_model(recs["train"], n_jobs=1, param_grid=GRID)
    taught = train_model(recs["train"], n_jobs=1, answers=answers, param_grid=GRID)
    assert PEG_IN_HOLE not in plain.segment.classes and USER not in plain.segment.classes
    assert {PEG_IN_HOLE, USER} <= set(taught.segment.classes) and {PEG_IN_HOLE, USER} <= set(taught.window.classes)
    assert taught.info["n_answers"] == len(answers) and taught.info["n_answer_demos"] == 1
    # each answer is a whole-skill example with its two shifted copies, as the recordings' skills
    assert taught.info["segment"]["n_samples"] == plain.info["segment"]["n_samples"] + 3 * len(answers)
    x, y = active.span_examples(answers, taught.variant, jitter=False)
    pred = np.asarray(taught.segment.classes)[taught.segment.predict(x)]
    assert np.mean(pred == y) >= 0.75, (pred, y)
    with pytest.raises(ValueError, match="at least two"):
        train_model(recs["train"][:1], n_jobs=1, param_grid=GRID)


def _store_with_answers(path, rec: Recording, model) -> int:
    """A real graph store: the demonstration appended with label questions on every contact skill, each
    answered with the truth where it is offered. Returns the number of answers."""
    seg = segment_recording(rec, model)
    skills = [{"label": s["label"], "t_start": s["start"], "t_end": s["end"],
               **({"scores": s["scores"]} if "scores" in s else {})} for s in seg.skills()]
    store = GraphStore(path)
    try:
        store.append_demo("d-answer", skills, [smp.slice_samples(rec, s["t_start"], s["t_end"]) for s in skills],
                          lambda new: qs.ask(new, "d-answer", margin=1.01))
        answered = 0
        for q in store.open_questions():
            truth = max(rec.truth, key=lambda t: min(t["t_end"], q["t_end"]) - max(t["t_start"], q["t_start"]))
            if q["kind"] == "label" and truth["label"] in q["options"]:
                store.answer(q["id"], {"choice": truth["label"]})
                answered += 1
        return answered
    finally:
        store.close()


def test_cli_train_uses_the_answers_of_a_graph_store(recs, tmp_path, capsys) -> None:
    data = tmp_path / "data"
    data.mkdir()
    for i, rec in enumerate(recs["train"]):
        write_recording(rec, data / f"demo{i}.mcap")
    db = tmp_path / "graph.db"
    n = _store_with_answers(db, recs["answer"][0], load_model(DEFAULT_MODEL))
    assert n >= 1
    examples = load_examples(db)
    assert len(examples) == n
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(data), "--out", str(out), "--jobs", "1", "--answers", str(db)]) == 0
    assert f"and {n} answers" in capsys.readouterr().out
    model = load_model(out)
    assert model.info["n_answers"] == n and {e.label for e in examples} <= set(model.segment.classes)
    assert main(["train", "--data", str(data), "--out", str(out), "--answers", str(tmp_path / "none.db")]) == 2
    err = capsys.readouterr().err
    assert "no graph-store database" in err and err.count("\n") == 1


def test_active_curve_runs_on_a_tiny_set(recs, tmp_path, capsys) -> None:
    pool, test = tmp_path / "pool", tmp_path / "test"
    pool.mkdir()
    test.mkdir()
    for i, rec in enumerate(recs["train"] + recs["answer"]):
        write_recording(rec, pool / f"demo{i}.mcap")
    write_recording(simulate("thesis-sequence", seed=34), test / "demo.mcap")
    plots = tmp_path / "plots"
    assert main(["active-curve", "--train", str(pool), "--test", str(test), "--json", "--plots", str(plots),
                 "--repetitions", "2", "--budget", "3", "--answer-demos", "2", "--orders", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    for strategy in ("margin", "random"):
        curve = report["curves"][strategy]["mean"]
        assert len(curve) == 4 and all(0.0 <= v <= 1.0 for v in curve)
    assert report["labelled"][0] == report["seed_set"] >= 2
    q = report["questions"]
    assert q["rule"] == "graph store" and q["answer_demos"] == 2 and q["orders"] == 2
    assert [len(stream) for stream in q["asked_while_teaching"]] == [2, 2]
    assert q["before"]["demos"] == q["after"]["demos"] == 1
    assert 0.0 < report["calibration"]["temperature_fitted"] < 20.0
    assert (plots / "active-learning.png").stat().st_size > 20_000
    assert main(["active-curve", "--train", str(pool), "--test", str(test), "--budget", "0"]) == 2
    assert "--budget must be at least 1" in capsys.readouterr().err
