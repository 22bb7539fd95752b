"""How far a recording's features lie from what the model was trained on (issue 18): `intap segment --explain`.

Each SVM of a model keeps the mean and the scale of its training features (its `StandardScaler`), so a
feature's z-score, (value - mean) / scale, says how many training standard deviations away it is. The window
SVM's features are those of every sample's window; the segment SVM's those of each contact segment the
recording is segmented into. A model meets data it never saw where many features lie beyond a few standard
deviations: its RBF kernels then vanish and only the intercepts decide (every segment scored alike).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from services.segmenter.core import segment_signals
from services.segmenter.features import sample_channels, segment_features, sliding_features
from services.segmenter.model import SegmentationModel, SvmArrays
from services.segmenter.resample import prepare
from shared.recording import Recording
from shared.skills import is_contact

#: a feature beyond this many training standard deviations is out of range
OUT_OF_RANGE_Z = 4.0


@dataclass
class FeatureRange:
    """One feature's z-scores over a recording's windows or segments."""

    name: str
    median_abs_z: float
    p95_abs_z: float
    share_out: float  # of the windows (segments) with |z| > OUT_OF_RANGE_Z
    median_z: float  # signed: above (+) or below (-) the training mean

    def row(self) -> dict[str, Any]:
        return {"feature": self.name, "median_abs_z": round(self.median_abs_z, 2),
                "p95_abs_z": round(self.p95_abs_z, 2), "share_out": round(self.share_out, 3),
                "median_z": round(self.median_z, 2)}


def z_scores(svm: SvmArrays, x: np.ndarray) -> np.ndarray:
    """(rows, features) z-scores of feature rows `x` against the SVM's training scaler."""
    return (x - svm.mean) / np.where(svm.scale > 0, svm.scale, 1.0)


def ranges(names: list[str], z: np.ndarray) -> list[FeatureRange]:
    """Per feature, how far its rows lie; the furthest (median |z|) first."""
    if not len(z):
        return []
    a = np.abs(z)
    out = [FeatureRange(n, float(np.median(a[:, j])), float(np.percentile(a[:, j], 95)),
                        float(np.mean(a[:, j] > OUT_OF_RANGE_Z)), float(np.median(z[:, j])))
           for j, n in enumerate(names)]
    return sorted(out, key=lambda r: -r.median_abs_z)


def explain(rec: Recording, model: SegmentationModel) -> dict[str, Any]:
    """The recording's window and contact-segment features against the model's training ranges."""
    sig = prepare(rec)
    channels = sample_channels(sig)
    seg = segment_signals(sig, model)
    zw = z_scores(model.window, sliding_features(channels, model.variant))
    contact = [(s.start, s.end) for s in seg.combined if is_contact(s.label)]
    zs = z_scores(model.segment, segment_features(channels, contact, model.variant)) if contact else np.empty(
        (0, len(model.feature_names)))
    return {
        "variant": model.variant,
        "windows": len(zw), "contact_segments": len(contact),
        # the share of windows (segments) with at least one feature out of range
        "windows_out": float(np.mean((np.abs(zw) > OUT_OF_RANGE_Z).any(axis=1))) if len(zw) else 0.0,
        "segments_out": float(np.mean((np.abs(zs) > OUT_OF_RANGE_Z).any(axis=1))) if len(zs) else 0.0,
        "window_features": [r.row() for r in ranges(model.feature_names, zw)],
        "segment_features": [r.row() for r in ranges(model.feature_names, zs)],
    }


def explain_text(report: dict[str, Any], top: int = 12) -> str:
    """The report as a table for a person: the features furthest from the training ranges first."""
    lines = [f"features ({report['variant']}) against the model's training ranges; out of range: |z| > "
             f"{OUT_OF_RANGE_Z:g} training standard deviations",
             f"windows: {report['windows']}, {report['windows_out']:.0%} with a feature out of range; "
             f"contact segments: {report['contact_segments']}, {report['segments_out']:.0%} with one"]
    for title, rows in (("window features", report["window_features"]),
                        ("contact-segment features", report["segment_features"])):
        if not rows:
            continue
        lines.append(f"{title} (furthest {min(top, len(rows))} of {len(rows)}):")
        lines.append(f"  {'feature':44s} {'median |z|':>10s} {'p95 |z|':>8s} {'out':>6s} {'median z':>9s}")
        for r in rows[:top]:
            lines.append(f"  {r['feature']:44s} {r['median_abs_z']:10.1f} {r['p95_abs_z']:8.1f} "
                         f"{r['share_out']:6.0%} {r['median_z']:9.1f}")
    return "\n".join(lines)
