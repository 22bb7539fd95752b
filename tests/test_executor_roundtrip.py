"""The executor's round trip on the real cell with the packaged segmentation model, one seed each: a taught
stamping and a taught assembly graph are replayed, learned and executed; the execution, segmented again, has the
graph's skill sequence, does the task, and presses and slides with the demonstrated force (the 10-seed
figures: `python -m services.executor.roundtrip`)."""

from __future__ import annotations

import pytest

from services.executor.roundtrip import roundtrip
from services.segmenter.service import DEFAULT_MODEL

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")


def test_stamping_round_trip_gives_the_taught_sequence_back():
    """Seed 5: before the references were anchored at their ends, the Move after the ink pad's Press started
    8 mm into the pad and the execution read Press, Slide where Press was taught."""
    from services.segmenter.model import load_model

    r = roundtrip("stamping", 5, load_model(DEFAULT_MODEL))
    assert r["replay"] == "done" and r["execution"] == "done", r["message"]
    assert r["executed"] == r["graph"], f"taught {r['graph']}, executed {r['executed']}"
    assert r["success"], r["why"]
    assert r["demo_success"], "the person did the task too"
    assert r["forces"] and all(f["executed"] == pytest.approx(f["demonstrated"], rel=0.2) for f in r["forces"])


def test_assembly_round_trip_slides_the_glue_and_presses_the_part():
    """Seed 0: the glue stick slides over the area (the demonstration's 11 cm, two strokes, before the
    simulated person's hand ran ahead of the friction: 1.7 cm, a failed task), the part is placed on it and
    pressed; the execution has the taught sequence and does the task."""
    from services.segmenter.model import load_model

    r = roundtrip("assembly", 0, load_model(DEFAULT_MODEL))
    assert r["replay"] == "done" and r["execution"] == "done", r["message"]
    assert r["demo_success"], r["demo_why"]
    assert r["executed"] == r["graph"], f"taught {r['graph']}, executed {r['executed']}"
    assert r["success"], r["why"]
    assert [f["label"] for f in r["forces"]] == ["slide", "press"]
    assert all(f["executed"] == pytest.approx(f["demonstrated"], rel=0.2) for f in r["forces"])
