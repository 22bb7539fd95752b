"""The segmentation model: two RBF SVMs (thesis 3.1.2), their training, and a safe file format.

- the window SVM labels each 50 Hz sample from its 0.4 s window (trained on whole skills and on
  window-sized parts of them); the segment SVM scores whole candidate segments (trained on whole skills);
- training is `Pipeline(StandardScaler, SVC)` with `GridSearchCV` over C and gamma, folds grouped by
  demonstration (`GroupKFold`), so no demonstration's windows are in both training and validation;
- the fitted pipelines are exported as plain arrays (scaler, support vectors, dual coefficients) and
  evaluated with numpy (the same numbers as `SVC.decision_function`, checked in the tests): the file is an
  `.npz` read with `allow_pickle=False` plus JSON metadata, with a format version and a SHA-256 of the
  content, so loading executes no code and a tampered or foreign file is refused with a clear message;
- the support vectors, their classes (from `n_support`) and C are what an SVM needs to learn more examples
  (`SvmArrays.refit_with`): the SVM on its own support vectors is the SVM on all its training data.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.model_selection import GridSearchCV, GroupKFold
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from services.segmenter.features import VARIANTS, feature_names

log = logging.getLogger(__name__)

MODEL_FORMAT = "intap-segmenter-model/1"
PARAM_GRID: dict[str, list[float]] = {"svc__C": [1.0, 10.0, 100.0], "svc__gamma": [0.004, 0.016, 0.064]}
_SVM_ARRAYS = ("mean", "scale", "sv", "dual_coef", "intercept", "n_support")


def _pair_matrices(n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_pairs, n_classes) indicators of each one-vs-one pair's first and second class, pairs (0,1), (0,2), ..."""
    pairs = [(i, j) for i in range(n_classes) for j in range(i + 1, n_classes)]
    first, second = np.zeros((len(pairs), n_classes)), np.zeros((len(pairs), n_classes))
    for k, (i, j) in enumerate(pairs):
        first[k, i] = second[k, j] = 1.0
    return first, second


def _votes_and_margins(dec: np.ndarray, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per class: the one-vs-one votes won and the summed one-vs-one margins (sklearn's confidences), as two
    matrix products over the pair indicators of `_pair_matrices`."""
    win = dec >= 0
    return win @ first + ~win @ second, dec @ (first - second)


@dataclass
class SvmArrays:
    """A fitted `Pipeline(StandardScaler, SVC(kernel="rbf"))` as arrays."""

    classes: tuple[str, ...]
    gamma: float
    mean: np.ndarray
    scale: np.ndarray
    sv: np.ndarray
    dual_coef: np.ndarray
    intercept: np.ndarray
    n_support: np.ndarray
    C: float = 0.0  # the soft-margin constant it was fitted with (0: unknown, as in files before it was kept)
    _sv_scaled: np.ndarray = field(init=False, repr=False)
    _sv_term: np.ndarray = field(init=False, repr=False)
    _pair_coef: np.ndarray = field(init=False, repr=False)
    _pairs: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # exp(-g |z - s|^2) = exp(2g z.s - g |z|^2 - g |s|^2); one matrix holds every pair's coefficients
        self._sv_scaled = np.ascontiguousarray((2.0 * self.gamma) * self.sv.T)
        self._sv_term = self.gamma * np.sum(self.sv * self.sv, axis=1)
        n = len(self.classes)
        starts = np.concatenate([[0], np.cumsum(self.n_support)])
        coef = np.zeros((len(self.sv), n * (n - 1) // 2))
        k = 0
        for i in range(n):
            si = slice(starts[i], starts[i + 1])
            for j in range(i + 1, n):
                sj = slice(starts[j], starts[j + 1])
                coef[si, k] = self.dual_coef[j - 1, si]
                coef[sj, k] = self.dual_coef[i, sj]
                k += 1
        self._pair_coef = coef
        self._pairs = _pair_matrices(n)

    @classmethod
    def from_pipeline(cls, pipe: Pipeline) -> SvmArrays:
        scaler, svc = pipe.named_steps["scale"], pipe.named_steps["svc"]
        if len(svc.classes_) < 2:
            raise ValueError("an SVM needs at least two classes in the training data")
        return cls(tuple(str(c) for c in svc.classes_), float(svc._gamma), scaler.mean_.copy(),
                   scaler.scale_.copy(), svc.support_vectors_.copy(), svc.dual_coef_.copy(),
                   svc.intercept_.copy(), svc.n_support_.astype(np.int64), float(svc.C))

    def sv_labels(self) -> np.ndarray:
        """(n_sv,) the class of each support vector (libsvm keeps them grouped by class)."""
        return np.repeat(np.asarray(self.classes), self.n_support)

    def refit_with(self, x: np.ndarray, y: np.ndarray) -> SvmArrays:
        """The SVM refitted on its support vectors plus the examples `x` (n, features; unscaled) with labels
        `y`, same scaler, C and gamma.

        Without new examples this is the SVM itself (the examples that are no support vectors have zero
        dual coefficients: dropping them leaves the optimum where it was). With new examples it is the
        incremental SVM of Syed et al. (1999): exact when no dropped example would become a support vector
        of the new optimum, an approximation otherwise (`active.refit_gap` measures how close).
        """
        if self.C <= 0:
            raise ValueError("this SVM does not know its C (an older model file): retrain it with `intap train`")
        x = np.asarray(x, float).reshape(-1, self.sv.shape[1])
        y = np.asarray(y).astype(str).reshape(-1)
        if len(x) != len(y):
            raise ValueError(f"{len(x)} examples but {len(y)} labels")
        z = np.concatenate([self.sv, (x - self.mean) / self.scale])
        labels = np.concatenate([self.sv_labels(), y])
        svc = SVC(kernel="rbf", C=self.C, gamma=self.gamma, cache_size=500).fit(z, labels)
        return SvmArrays(tuple(str(c) for c in svc.classes_), self.gamma, self.mean, self.scale,
                         svc.support_vectors_.copy(), svc.dual_coef_.copy(), svc.intercept_.copy(),
                         svc.n_support_.astype(np.int64), self.C)

    def ovo(self, x: np.ndarray) -> np.ndarray:
        """(n, n_pairs) one-vs-one decision values, pairs (0,1), (0,2), ... as libsvm."""
        z = (x - self.mean) / self.scale
        arg = z @ self._sv_scaled
        arg -= self._sv_term
        arg -= (self.gamma * np.sum(z * z, axis=1))[:, None]
        np.minimum(arg, 0.0, out=arg)  # the squared distance is never negative
        np.exp(arg, out=arg)
        return arg @ self._pair_coef + self.intercept

    def support_distance(self, x: np.ndarray) -> np.ndarray:
        """(n,) each row's distance to its nearest support vector, in training standard deviations (the
        scaled space the kernel works in): far from every one, the RBF kernels vanish and only the
        intercepts decide, whatever the row holds."""
        if len(x) == 0:
            return np.zeros(0)
        z = (x - self.mean) / self.scale
        d2 = np.sum(z * z, axis=1)[:, None] - z @ (self._sv_scaled / self.gamma) + self._sv_term / self.gamma
        return np.sqrt(np.maximum(d2.min(axis=1), 0.0))

    def decision(self, x: np.ndarray) -> np.ndarray:
        """(n, n_classes) one-vs-rest scores (sklearn's `decision_function` with shape "ovr": votes plus
        squashed summed margins)."""
        if len(x) == 0:
            return np.zeros((0, len(self.classes)))
        dec = self.ovo(x)
        if len(self.classes) == 2:
            return np.stack([-dec[:, 0], dec[:, 0]], axis=1)
        votes, conf = _votes_and_margins(dec, *self._pairs)
        return votes + conf / (3 * (np.abs(conf) + 1))

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(n,) indices into `classes`."""
        return np.argmax(self.decision(x), axis=1)


@dataclass
class SegmentationModel:
    window: SvmArrays
    segment: SvmArrays
    variant: str
    feature_names: list[str]
    info: dict[str, Any] = field(default_factory=dict)


def fit_svm(x: np.ndarray, y: np.ndarray, groups: np.ndarray, n_jobs: int = 2,
            param_grid: dict[str, list[float]] | None = None) -> tuple[Pipeline, dict[str, Any]]:
    """Grid search over C and gamma with folds grouped by demonstration; returns the refit pipeline."""
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        raise ValueError("training needs at least two demonstrations (cross-validation groups)")
    pipe = Pipeline([("scale", StandardScaler()), ("svc", SVC(kernel="rbf", cache_size=500))])
    search = GridSearchCV(pipe, param_grid or PARAM_GRID, cv=GroupKFold(n_splits=min(5, n_groups)),
                          scoring="balanced_accuracy", n_jobs=n_jobs, error_score="raise")
    search.fit(x, y, groups=groups)
    info = {"best_params": {k: float(v) for k, v in search.best_params_.items()},
            "cv_balanced_accuracy": float(search.best_score_), "n_samples": int(len(x)),
            "n_support_vectors": int(search.best_estimator_.named_steps["svc"].support_vectors_.shape[0])}
    return search.best_estimator_, info


def _arrays(model: SegmentationModel) -> dict[str, np.ndarray]:
    out = {}
    for prefix, svm in (("window", model.window), ("segment", model.segment)):
        for name in _SVM_ARRAYS:
            out[f"{prefix}__{name}"] = np.ascontiguousarray(getattr(svm, name))
    return out


def _digest(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(arrays):
        a = arrays[name]
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_model(model: SegmentationModel, path: str | Path) -> Path:
    """Write the model as .npz (arrays + JSON metadata with format version and content hash)."""
    path = Path(path)
    arrays = _arrays(model)
    meta = {"format": MODEL_FORMAT, "variant": model.variant, "feature_names": model.feature_names,
            "window": {"classes": list(model.window.classes), "gamma": model.window.gamma, "C": model.window.C},
            "segment": {"classes": list(model.segment.classes), "gamma": model.segment.gamma,
                        "C": model.segment.C},
            "info": model.info}
    meta_full = {**meta, "sha256": _digest(arrays, meta)}
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        np.savez_compressed(f, meta=np.frombuffer(json.dumps(meta_full).encode(), dtype=np.uint8), **arrays)
    return path


def load_model(path: str | Path) -> SegmentationModel:
    """Read a model written by `save_model`; ValueError if it is not one, another version, or altered."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path} is not a segmentation model file ({e})") from None
    try:
        meta_full = json.loads(arrays.pop("meta").tobytes().decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"{path} is not a segmentation model file (no metadata)") from None
    fmt = meta_full.get("format")
    if fmt != MODEL_FORMAT:
        raise ValueError(f"{path}: model format {fmt!r} is not {MODEL_FORMAT!r}; retrain with `intap train`")
    stored = meta_full.pop("sha256", None)
    if stored != _digest(arrays, meta_full):
        raise ValueError(f"{path}: model content does not match its hash (altered or damaged); refusing it")
    info = dict(meta_full.get("info", {}))
    try:
        svms = [SvmArrays(tuple(meta_full[p]["classes"]), float(meta_full[p]["gamma"]),
                          *(arrays[f"{p}__{n}"] for n in _SVM_ARRAYS), _stored_c(meta_full[p], info.get(p, {})))
                for p in ("window", "segment")]
    except KeyError as e:
        raise ValueError(f"{path}: model file lacks {e}") from None
    variant, names = meta_full["variant"], list(meta_full["feature_names"])
    if variant not in VARIANTS or names != feature_names(variant):
        raise ValueError(f"{path}: the model's {variant!r} features are not this version's; retrain with `intap train`")
    return SegmentationModel(svms[0], svms[1], variant, names, info)


def _stored_c(meta: dict[str, Any], info: dict[str, Any]) -> float:
    """C of one SVM: its own field, or (files written before it was kept) the grid search's choice."""
    c = meta.get("C", info.get("best_params", {}).get("svc__C", 0.0))
    return float(c) if isinstance(c, int | float) else 0.0
