"""`intap segment --explain`: a recording's features against the packaged model's training ranges (issue 18).
A simulated demonstration like the training data has few features out of range; the same demonstration with
its wrench ten times larger (another sensor's scale) has the force features far out, and says so."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from cli.main import main
from services.segmenter.explain import OUT_OF_RANGE_Z, explain
from services.segmenter.model import load_model
from services.segmenter.service import DEFAULT_MODEL
from shared.recording_files import write_mcap

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]


@pytest.fixture(scope="module")
def demo():
    simulate = pytest.importorskip("services.sensor_sim.simulate")
    return simulate.simulate("stamping", 11)


def test_a_demonstration_like_the_training_data_is_in_range_and_a_rescaled_wrench_is_not(demo):
    model = load_model(DEFAULT_MODEL)
    like = explain(demo, model)
    assert like["windows"] > 1000 and like["contact_segments"] >= 1
    assert like["windows_out"] < 0.3, like["windows_out"]
    assert like["window_features"][0]["median_abs_z"] < OUT_OF_RANGE_Z, like["window_features"][:3]

    loud = explain(replace(demo, ft=demo.ft * 10.0), model)
    assert loud["windows_out"] > 0.5 and loud["segments_out"] == 1.0, (loud["windows_out"], loud["segments_out"])
    top = [r["feature"] for r in loud["segment_features"][:5]]
    assert all(f.startswith(("force", "torque", "mean_power")) for f in top), top
    assert loud["segment_features"][0]["median_abs_z"] > OUT_OF_RANGE_Z
    assert loud["segment_features"][0]["median_z"] > 0, "ten times the force lies above the training mean"


def test_the_cli_prints_the_furthest_features_and_gives_them_in_json(demo, tmp_path, capsys):
    path = tmp_path / "demo.mcap"
    write_mcap(demo, path)
    assert main(["segment", str(path), "--explain"]) == 0
    out = capsys.readouterr().out
    assert "features (directional) against the model's training ranges" in out
    assert "contact-segment features (furthest" in out and "median |z|" in out
    assert main(["segment", str(path), "--explain", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["explain"]
    assert {"feature", "median_abs_z", "p95_abs_z", "share_out", "median_z"} == set(report["window_features"][0])
    assert len(report["window_features"]) == len(load_model(DEFAULT_MODEL).feature_names)


def test_segments_far_from_the_training_data_are_marked_unknown_with_their_own_lower_scores(demo, capsys, tmp_path):
    from services.segmenter.core import segment_recording
    from shared.skills import CONTACT_SKILLS

    model = load_model(DEFAULT_MODEL)
    like = [s for s in segment_recording(demo, model).skills() if s["label"] in CONTACT_SKILLS]
    assert like and not any(s.get("unknown") for s in like), like
    loud = [s for s in segment_recording(replace(demo, ft=demo.ft * 10.0), model).skills()
            if s["label"] in CONTACT_SKILLS]
    unknown = [s for s in loud if s.get("unknown")]
    assert len(unknown) >= len(loud) - 1 and len(unknown) >= 2, loud
    assert all(s["score"] < max(s["scores"].values()) for s in unknown), "lowered with the distance"
    assert len({s["score"] for s in unknown}) == len(unknown), "no two share a score"
    path = tmp_path / "loud.mcap"
    write_mcap(replace(demo, ft=demo.ft * 10.0), path)
    assert main(["segment", str(path), "--json"]) == 0
    assert any(s.get("unknown") for s in json.loads(capsys.readouterr().out)["skills"])


def test_the_time_line_view_of_a_demonstration_beside_its_skills(demo, tmp_path, capsys):
    """`intap segment --keyframes`: the keyframes of the same demonstration and both counts (issue 24)."""
    path = tmp_path / "demo.mcap"
    write_mcap(demo, path)
    assert main(["segment", str(path), "--keyframes", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    frames = out["keyframes"]
    assert frames[0]["why"] == "start" and frames[-1]["why"] == "end"
    assert {"path", "gripper"} <= {k["why"] for k in frames}
    assert len(frames) > len(out["skills"]) / 2
    assert main(["segment", str(path), "--keyframes"]) == 0
    text = capsys.readouterr().out
    assert f"{len(out['skills'])} skills; the time-line view of the same demonstration has {len(frames)} keyframes" \
        in text
    assert main(["segment", str(path), "--keyframes", "--position-tol", "0"]) == 2
    assert "tolerances must be > 0" in capsys.readouterr().err
