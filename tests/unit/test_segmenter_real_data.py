"""The packaged segmenter on real robot recordings (`../shared/data/peeling`, kinesthetic peeling on a KUKA LWR,
100 Hz, no gripper, no tool announced): `intap segment` reads them, and its contact skills start and end where
the data set's peeling strokes (`phase3`) do. Skipped when `../shared` is not beside the project."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main
from services.segmenter.service import DEFAULT_MODEL
from shared.recording_files import read_labels_csv
from shared.skills import CONTACT_SKILLS
from tests.conftest import HANDBOOK

PEELING = HANDBOOK / "data" / "peeling"
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (PEELING / "demo1.csv").exists(), reason="../shared/data is absent"),
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]


def _contact_spans(skills: list[dict]) -> list[tuple[float, float]]:
    """The contact skills, neighbours joined (the strokes are compared, not the skills' names)."""
    spans: list[list[float]] = []
    for s in skills:
        if s["label"] not in CONTACT_SKILLS:
            continue
        if spans and abs(spans[-1][1] - s["start"]) < 1e-6:
            spans[-1][1] = s["end"]
        else:
            spans.append([s["start"], s["end"]])
    return [(a, b) for a, b in spans]


@pytest.mark.parametrize("name", ["demo1", "demo2"])
def test_contact_skills_fall_on_the_peeling_strokes(name: str, capsys) -> None:
    assert main(["segment", str(PEELING / f"{name}.csv"), "--json"]) == 0
    spans = _contact_spans(json.loads(capsys.readouterr().out)["skills"])
    strokes = [(float(r["t_start"]), float(r["t_end"])) for r in read_labels_csv(PEELING / f"{name}.labels.csv")
               if r["label"] == "phase3"]
    # measured: demo1 16 spans for 18 strokes, demo2 12 for 13; before the gate's free-motion limit demo2
    # was one contact skill over all 13 strokes and the motion between them
    assert 0.8 * len(strokes) <= len(spans) <= 1.2 * len(strokes), (len(spans), len(strokes))
    found = np.array([t for span in spans for t in span])
    gaps = np.array([np.abs(found - t).min() for stroke in strokes for t in stroke])
    assert np.median(gaps) < 0.3 and np.mean(gaps <= 1.0) >= 0.8, np.round(gaps, 2)  # measured 0.22 / 0.18 s
