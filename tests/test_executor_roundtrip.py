"""The executor's round trip on the real cell with the packaged segmentation model, one seed: a taught stamping
graph is replayed, learned and executed; the execution, segmented again, has the graph's skill sequence, does
the task, and presses with the demonstrated force (the 10-seed figures: `python -m services.executor.roundtrip`)."""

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
