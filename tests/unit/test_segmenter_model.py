"""The SVMs as arrays (same decisions as scikit-learn's) and the model file's refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from services.segmenter import model as mdl
from services.segmenter.features import feature_names


def _fit(n_classes: int, seed: int = 0, width: int = 5) -> tuple[Pipeline, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(240, width))
    y = np.array(list("abcdef"[:n_classes]))[rng.integers(0, n_classes, 240)]
    x[:, 0] += (y == "a") * 2.0
    pipe = Pipeline([("scale", StandardScaler()), ("svc", SVC(C=3.0, gamma=0.2))]).fit(x, y)
    return pipe, rng.normal(size=(40, width))


@pytest.mark.parametrize("n_classes", [2, 3, 6])
def test_decisions_equal_sklearn(n_classes: int) -> None:
    pipe, x = _fit(n_classes)
    arrays = mdl.SvmArrays.from_pipeline(pipe)
    ref = pipe.decision_function(x)
    ours = arrays.decision(x)
    if n_classes == 2:
        np.testing.assert_allclose(ours[:, 1], ref, rtol=1e-9, atol=1e-9)
    else:
        np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
    assert arrays.classes == tuple(pipe.classes_)


def _model(variant: str = "thesis", names: list[str] | None = None) -> mdl.SegmentationModel:
    names = feature_names(variant) if names is None else names
    pipe, _ = _fit(3, width=len(names))
    svm = mdl.SvmArrays.from_pipeline(pipe)
    return mdl.SegmentationModel(svm, svm, variant, names, {"note": "test"})


def test_features_of_another_version_refused(tmp_path) -> None:
    """A model whose features are not this version's (e.g. a directional model from before the last two
    directional features) is refused with a clear message, not evaluated with shifted columns."""
    path = mdl.save_model(_model("directional", feature_names("directional")[:-2]), tmp_path / "m.npz")
    with pytest.raises(ValueError, match="features are not this version's; retrain"):
        mdl.load_model(path)


def test_save_load_and_version_refusal(tmp_path) -> None:
    path = mdl.save_model(_model(), tmp_path / "m.npz")
    again = mdl.load_model(path)
    assert again.variant == "thesis" and again.info == {"note": "test"}
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    meta.pop("sha256")
    meta["format"] = "intap-segmenter-model/0"
    meta["sha256"] = mdl._digest(arrays, {k: v for k, v in meta.items() if k != "sha256"})
    other = tmp_path / "old.npz"
    np.savez(other, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    with pytest.raises(ValueError, match="model format 'intap-segmenter-model/0' is not"):
        mdl.load_model(other)
    # a changed number with the old hash
    arrays["window__intercept"] = arrays["window__intercept"] + 1e-3
    meta["format"] = mdl.MODEL_FORMAT
    meta["sha256"] = json.loads(np.load(path)["meta"].tobytes())["sha256"]
    changed = tmp_path / "changed.npz"
    np.savez(changed, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    with pytest.raises(ValueError, match="does not match its hash"):
        mdl.load_model(changed)
