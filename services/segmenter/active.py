"""Active learning on the segmenter side (issue 8): calibrated contact scores, the question margin, the
online update of the segment SVM from answered questions, and the label-efficiency experiment
(`intap active-curve`).

- `calibrated`: the segment SVM's one-vs-rest decision on a segment, restricted to the contact skills, as a
  softmax with temperature `TEMPERATURE` (fitted on held-out demonstrations by `fit_temperature`): scores
  in [0, 1] summing to 1, the `scores` of a contact skill in `graph/final` and `intap segment --json`;
- `is_ambiguous`: a contact skill whose top two scores are closer than `shared.skills.ASK_MARGIN` is worth
  a question (the graph store's label questions use the same margin);
- `learn`: the model with its segment SVM refitted on its support vectors plus answered spans
  (`SvmArrays.refit_with`), what the segmenter service does on `graph/labelled`;
- `active_curve`: accuracy on held-out demonstrations against the number of labelled segments, for
  smallest-margin queries against random ones, and the questions asked per held-out demonstration before
  and after the model learned from the answers.

Only numpy and the skill names are imported at the top.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.skills import ASK_MARGIN, CONTACT_SKILLS, DATA_DRIVEN_CLASSES

if TYPE_CHECKING:
    from services.segmenter.core import Segmentation
    from services.segmenter.model import SegmentationModel, SvmArrays
    from services.segmenter.training import LabelledSpan
    from shared.recording import Recording

log = logging.getLogger(__name__)

#: scale of the segment SVM's one-vs-one decision values in the pairwise sigmoids of `calibrated`. Fitted by
#: `fit_temperature` (least negative log-likelihood of the true label) on the 270 contact skills the default
#: model found in 40 simulated demonstrations none of its training saw (seed 3001); `intap active-curve` refits
#: it on its held-out set as a check ("calibration"; services/segmenter/README.md). The tiling combination
#: (core.SEGMENT_COST) fits a sharper value; T stays 0.54 because ASK_MARGIN was chosen with it, and the two are
#: to be chosen again together (the refits: docs/performance.md, "Active learning").
TEMPERATURE = 0.54


# ------------------------------------------------------------------------------------------- scores
def calibrated(ovo: np.ndarray, classes: Sequence[str],
               temperature: float = TEMPERATURE) -> tuple[list[str], np.ndarray]:
    """(contact class names, (n, n_contact) scores in [0, 1] summing to 1) from the one-vs-one decision
    values (n, n_pairs; `SvmArrays.ovo`, pairs (0,1), (0,2), ... of `classes`).

    Each pair of contact classes gives P(i | i or j) = sigmoid(d_ij / temperature) (Platt's sigmoid with
    a fitted scale and no offset); the pairs are coupled into one distribution by Wu, Lin and Weng's
    second method (2004, as libsvm's probability estimates): p minimising sum_i sum_j (r_ji p_i - r_ij p_j)^2
    subject to sum p = 1, a small linear system per segment. Move's pairs are left out: the question is
    which contact skill a contact is.
    """
    cols = [i for i, c in enumerate(classes) if c in CONTACT_SKILLS]
    if not cols:
        raise ValueError(f"the SVM knows no contact skill (classes {', '.join(classes)})")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, not {temperature}")
    ovo = np.asarray(ovo, float)
    n, k = len(ovo), len(cols)
    pair = {}
    for i in range(len(classes)):
        for j in range(i + 1, len(classes)):
            pair[i, j] = len(pair)
    if ovo.shape[1:] != (len(pair),):
        raise ValueError(f"expected {len(pair)} one-vs-one decision values per row, got shape {ovo.shape}")
    r = np.full((n, k, k), 0.5)  # r[:, a, b] = P(a | a or b)
    for a in range(k):
        for b in range(a + 1, k):
            p_ab = 1.0 / (1.0 + np.exp(-np.clip(ovo[:, pair[cols[a], cols[b]]] / temperature, -50, 50)))
            r[:, a, b], r[:, b, a] = p_ab, 1.0 - p_ab
    q = -r.transpose(0, 2, 1) * r  # Q_ab = -r_ba r_ab
    idx = np.arange(k)
    q[:, idx, idx] = np.sum(np.square(r.transpose(0, 2, 1)), axis=2) - 0.25  # Q_aa = sum_{b != a} r_ba^2
    system = np.zeros((n, k + 1, k + 1))
    system[:, :k, :k] = q
    system[:, :k, k] = system[:, k, :k] = 1.0
    rhs = np.zeros((n, k + 1))
    rhs[:, k] = 1.0
    p = np.clip(np.linalg.solve(system, rhs[..., None])[:, :k, 0], 0.0, None)
    return [classes[i] for i in cols], p / p.sum(axis=1, keepdims=True)


def margin(scores: Mapping[str, float]) -> float:
    """Top score minus the second (1.0 with a single candidate)."""
    top = sorted(scores.values(), reverse=True)
    if not top:
        raise ValueError("no scores")
    return float(top[0] - top[1]) if len(top) > 1 else 1.0


def is_ambiguous(scores: Mapping[str, float], ask_margin: float = ASK_MARGIN) -> bool:
    """The question rule: the top two scores are closer than `ask_margin`."""
    return margin(scores) < ask_margin


def fit_temperature(decision: np.ndarray, classes: Sequence[str], labels: Sequence[str]) -> float:
    """The temperature that minimises the negative log-likelihood of `labels` (contact skills) under
    `calibrated` of the one-vs-one `decision` values (a bounded search over 0.02..20)."""
    from scipy.optimize import minimize_scalar
    names, _ = calibrated(decision[:1], classes)
    keep = [i for i, lab in enumerate(labels) if lab in names]
    if len(keep) < 2:
        raise ValueError("fitting the temperature needs at least two contact examples")
    dec = np.asarray(decision, float)[keep]
    truth = np.array([names.index(labels[i]) for i in keep])

    def nll(log_t: float) -> float:
        p = calibrated(dec, classes, float(np.exp(log_t)))[1]
        return float(-np.mean(np.log(np.maximum(p[np.arange(len(p)), truth], 1e-300))))

    res = minimize_scalar(nll, bounds=(np.log(0.02), np.log(20.0)), method="bounded")
    return float(np.exp(res.x))


def margin_table(margins: np.ndarray, correct: np.ndarray,
                 thresholds: Sequence[float] = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7)) -> list[dict[str, float]]:
    """Per threshold: the share of contact skills asked about (margin below it), the share of the wrong
    ones among them, and the share of all wrong ones caught."""
    margins, correct = np.asarray(margins, float), np.asarray(correct, bool)
    wrong = ~correct
    out = []
    for m in thresholds:
        asked = margins < m
        out.append({"margin": float(m), "asked": _share(asked.sum(), len(asked)),
                    "wrong_among_asked": _share((asked & wrong).sum(), asked.sum()),
                    "wrong_caught": _share((asked & wrong).sum(), wrong.sum())})
    return out


def _share(a: int, b: int) -> float:
    return round(float(a) / float(b), 3) if b else 0.0


# ------------------------------------------------------------------------------------- online update
@dataclass(frozen=True)
class SpanLabel:
    """One answered span of a demonstration: the fields of `services.graph_store.answers.LabelledExample`."""

    demo_id: str
    label: str
    t_start: float
    t_end: float
    recording: Recording


def span_examples(examples: Sequence[LabelledSpan], variant: str, jitter_seed: int = 0,
                  jitter: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(features, labels) of the answered spans of the data-driven classes as whole-skill examples, each
    with the shifted copies training makes (`training.JITTER_COPIES`); the other labels are left out."""
    from services.segmenter.features import feature_names, sample_channels, segment_features
    from services.segmenter.resample import prepare
    from services.segmenter.training import JITTER, JITTER_COPIES, span_indices
    rng = np.random.default_rng(jitter_seed)
    by_rec: dict[int, tuple[Recording, list[LabelledSpan]]] = {}
    for ex in examples:
        if ex.label in DATA_DRIVEN_CLASSES:
            by_rec.setdefault(id(ex.recording), (ex.recording, []))[1].append(ex)
    rows, labels = [], []
    for rec, exs in by_rec.values():
        sig = prepare(rec)
        channels = sample_channels(sig)
        spans = []
        for ex in exs:
            a, b = span_indices(sig, ex.t_start, ex.t_end)
            spans.append((a, b))
            labels.append(ex.label)
            for _ in range(JITTER_COPIES if jitter else 0):
                s = int(np.clip(a + rng.integers(-JITTER, JITTER + 1), 0, len(sig) - 1))
                e = int(np.clip(b + rng.integers(-JITTER, JITTER + 1), s + 1, len(sig)))
                spans.append((s, e))
                labels.append(ex.label)
        rows.append(segment_features(channels, spans, variant))
    if not rows:
        return np.zeros((0, len(feature_names(variant)))), np.zeros(0, str)
    return np.concatenate(rows), np.asarray(labels)


def learn(model: SegmentationModel, examples: Sequence[LabelledSpan], jitter_seed: int = 0) -> SegmentationModel:
    """The model with its segment SVM refitted on its support vectors plus the answered spans (same scaler,
    C and gamma; the window SVM is kept). ValueError if no example is a Move or contact skill."""
    from services.segmenter.model import SegmentationModel
    x, y = span_examples(examples, model.variant, jitter_seed)
    if not len(y):
        raise ValueError("no answer names a Move or contact skill: nothing for the segment SVM to learn")
    info = dict(model.info)
    info["online_updates"] = int(info.get("online_updates", 0)) + 1
    info["online_examples"] = int(info.get("online_examples", 0)) + int(len(y))
    return SegmentationModel(model.window, model.segment.refit_with(x, y), model.variant,
                             list(model.feature_names), info)


def fit_arrays(x: np.ndarray, y: np.ndarray, mean: np.ndarray, scale: np.ndarray, c: float,
               gamma: float) -> SvmArrays:
    """An RBF SVM fitted on `x` (unscaled) with a fixed scaler, C and gamma, as arrays."""
    from sklearn.svm import SVC

    from services.segmenter.model import SvmArrays
    svc = SVC(kernel="rbf", C=c, gamma=gamma).fit((x - mean) / scale, y)
    return SvmArrays(tuple(str(k) for k in svc.classes_), float(gamma), mean, scale, svc.support_vectors_.copy(),
                     svc.dual_coef_.copy(), svc.intercept_.copy(), svc.n_support_.astype(np.int64), float(c))


def refit_gap(old_x: np.ndarray, old_y: np.ndarray, new_x: np.ndarray, new_y: np.ndarray,
              probe: np.ndarray, c: float, gamma: float) -> dict[str, float]:
    """How far the incremental refit (support vectors + new examples) is from the refit on all the old
    data plus the new examples, on the `probe` features: the largest and the mean difference of the
    one-vs-one decision values, and the share of probes whose label differs."""
    mean, scale = old_x.mean(axis=0), np.where(old_x.std(axis=0) > 0, old_x.std(axis=0), 1.0)
    svm = fit_arrays(old_x, old_y, mean, scale, c, gamma)
    inc = svm.refit_with(new_x, new_y)
    full = fit_arrays(np.concatenate([old_x, new_x]), np.concatenate([old_y, new_y]), mean, scale, c, gamma)
    if inc.classes != full.classes:
        raise ValueError("the two refits know different classes")
    a, b = inc.ovo(probe), full.ovo(probe)
    return {"max_decision_difference": round(float(np.abs(a - b).max()), 4),
            "mean_decision_difference": round(float(np.abs(a - b).mean()), 4),
            "label_disagreement": round(float(np.mean(inc.predict(probe) != full.predict(probe))), 4),
            "support_vectors_incremental": int(len(inc.sv)), "support_vectors_full": int(len(full.sv))}


# ----------------------------------------------------------------------------------- the experiment
@dataclass
class _Demo:
    """One demonstration's segmentation by a model, its contact skills and their truth."""

    rec: Recording
    seg: Segmentation
    truth: list[str]  # per combined contact skill: the ground-truth label covering most of it
    decision: np.ndarray  # per combined contact skill: the segment SVM's one-vs-one decision values


def _majority_truth(rec: Recording, seg: Segmentation, start: int, end: int) -> str:
    from services.segmenter.core import truth_segments
    best, label = 0, ""
    for s in truth_segments(rec, seg.t0, seg.n):
        overlap = min(s.end, end) - max(s.start, start)
        if overlap > best:
            best, label = overlap, s.label
    return label


def _segment(rec: Recording, model: SegmentationModel) -> _Demo:
    from services.segmenter.core import segment_signals
    from services.segmenter.features import sample_channels, segment_features
    from services.segmenter.resample import prepare
    sig = prepare(rec)
    seg = segment_signals(sig, model)
    contact = [s for s, sc in zip(seg.combined, seg.scores, strict=True) if sc is not None]
    dec = (model.segment.ovo(segment_features(sample_channels(sig), [(s.start, s.end) for s in contact],
                                              model.variant))
           if contact else np.zeros((0, len(model.segment.classes))))
    return _Demo(rec, seg, [_majority_truth(rec, seg, s.start, s.end) for s in contact], dec)


def _contact_skills(demo: _Demo) -> list[tuple[Any, dict[str, float], str]]:
    """(segment, scores, truth) of each contact skill of a segmented demonstration."""
    pairs = [(s, sc) for s, sc in zip(demo.seg.combined, demo.seg.scores, strict=True) if sc is not None]
    return [(s, sc, t) for (s, sc), t in zip(pairs, demo.truth, strict=True)]


@dataclass(frozen=True)
class Asked:
    """A question about contact skill `index` of a segmentation: `kind` "label" (choose among `options`) or
    "merge" (absorb it into skill `into`)."""

    kind: str
    index: int
    options: tuple[str, ...]
    into: int = -1


#: the questions about one segmentation (the graph store's rule, or `margin_questions`)
AskRule = Callable[["Recording", "Segmentation"], list[Asked]]


def margin_questions(rec: Recording, seg: Segmentation, ask_margin: float = ASK_MARGIN) -> list[Asked]:
    """The label questions of the margin rule alone: each contact skill whose top two scores are closer than
    `ask_margin`, offering those two."""
    out = []
    for i, sc in enumerate(seg.scores):
        if sc is not None and margin(sc) < ask_margin:
            out.append(Asked("label", i, tuple(sorted(sc, key=sc.get, reverse=True)[:2])))
    return out


def truthful_choice(kind: str, options: Sequence[str], truth: str) -> str | None:
    """A truthful teacher's answer to a question about a skill whose ground truth is `truth`: a label
    question's option that is the truth (None when it is not offered); for a merge question "keep" when the
    skill really is a Press, else "merge"."""
    from shared.skills import PRESS
    if kind == "label":
        return truth if truth in options else None
    return "keep" if truth == PRESS else "merge"


def teacher_answer(d: _Demo, q: Asked) -> SpanLabel | None:
    """What a truthful teacher answers (`truthful_choice`, the truth being what covers most of the skill), as
    the graph store turns it into a labelled span: a relabelled skill, a confirmed Press ("keep"), or the
    merged span with the label of the skill it joins."""
    from shared.skills import PRESS
    seg, rec = d.seg, d.rec
    s = seg.combined[q.index]
    choice = truthful_choice(q.kind, q.options, _majority_truth(rec, seg, s.start, s.end))
    demo = str(rec.meta.get("demo_id", ""))
    if choice is None:
        return None
    if q.kind == "label" or choice == "keep":
        return SpanLabel(demo, choice if q.kind == "label" else PRESS, seg.time(s.start), seg.time(s.end), rec)
    other = seg.combined[q.into]
    return SpanLabel(demo, other.label, seg.time(min(s.start, other.start)), seg.time(max(s.end, other.end)), rec)


def question_counts(demos: Sequence[_Demo], rule: AskRule) -> dict[str, Any]:
    """Questions per demonstration (label questions of the margin rule; and of `rule`, all and label ones),
    and the contact skills' label accuracy."""
    margin_asked = [len(margin_questions(d.rec, d.seg)) for d in demos]
    asked = [rule(d.rec, d.seg) for d in demos]
    skills = [(s.label == t) for d in demos for s, _, t in _contact_skills(d)]
    return {
        "demos": len(demos),
        "margin_questions_per_demo": _mean(margin_asked),
        "questions_per_demo": _mean([len(q) for q in asked]),
        "label_questions_per_demo": _mean([sum(x.kind == "label" for x in q) for q in asked]),
        "contact_skills": len(skills), "contact_accuracy": _share(sum(skills), len(skills))}


def _mean(values: Sequence[float]) -> float:
    return round(float(np.mean(values)), 3) if len(values) else 0.0


def teach_stream(demos: Sequence[Recording], model: SegmentationModel, rule: AskRule,
                 ) -> tuple[SegmentationModel, list[int], int, list[_Demo]]:
    """Teach the demonstrations one after the other: segment each with the current model, answer its
    questions truthfully (`teacher_answer`) and update the model before the next (`learn`). Returns the
    final model, the questions asked per demonstration, the number of answers learnt from, and the
    segmentations."""
    asked, done, n_answers = [], [], 0
    for rec in demos:
        d = _segment(rec, model)
        qs = rule(d.rec, d.seg)
        asked.append(len(qs))
        done.append(d)
        answers = [a for a in (teacher_answer(d, q) for q in qs) if a is not None and a.label in DATA_DRIVEN_CLASSES]
        if answers:
            model = learn(model, answers, jitter_seed=len(done))
            n_answers += len(answers)
    return model, asked, n_answers, done


def truth_contact_examples(recordings: Sequence[Recording], variant: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features, labels, demonstration index) of every ground-truth contact skill as a whole segment."""
    from services.segmenter.core import truth_segments
    from services.segmenter.features import feature_names, sample_channels, segment_features
    from services.segmenter.resample import prepare
    rows, labels, groups = [], [], []
    for g, rec in enumerate(recordings):
        sig = prepare(rec)
        spans = [s for s in truth_segments(rec, float(sig.t[0]), len(sig)) if s.label in CONTACT_SKILLS]
        if spans:
            rows.append(segment_features(sample_channels(sig), [(s.start, s.end) for s in spans], variant))
            labels += [s.label for s in spans]
            groups += [g] * len(spans)
    x = np.concatenate(rows) if rows else np.zeros((0, len(feature_names(variant))))
    return x, np.asarray(labels), np.asarray(groups)


def _grouped_accuracy(svm: SvmArrays, x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> float:
    """The mean over demonstrations of each one's share of correctly labelled contact skills."""
    pred = np.asarray(svm.classes)[svm.predict(x)]
    return float(np.mean([np.mean(pred[groups == g] == y[groups == g]) for g in np.unique(groups)]))


def _seed_svm(pool_x: np.ndarray, pool_y: np.ndarray, c: float, gamma: float, rng: np.random.Generator,
              seed_per_class: int) -> tuple[SvmArrays, np.ndarray]:
    """The SVM of a random seed set of `seed_per_class` pool segments per contact skill, and the mask of
    the labelled pool segments."""
    mean = pool_x.mean(axis=0)
    scale = np.where(pool_x.std(axis=0) > 0, pool_x.std(axis=0), 1.0)  # unlabelled data may set the scale
    seed = [int(i) for c_ in np.unique(pool_y)
            for i in rng.choice(np.flatnonzero(pool_y == c_), size=min(seed_per_class, int(np.sum(pool_y == c_))),
                                replace=False)]
    labelled = np.zeros(len(pool_y), bool)
    labelled[seed] = True
    return fit_arrays(pool_x[labelled], pool_y[labelled], mean, scale, c, gamma), labelled


def _ambiguous(svm: SvmArrays, x: np.ndarray) -> np.ndarray:
    if not len(x):
        return np.zeros(0, bool)
    _, p = calibrated(svm.ovo(x), svm.classes)
    top = np.sort(p, axis=1)
    return (top[:, -1] - top[:, -2]) < ASK_MARGIN


def seed_questions(pool: tuple[np.ndarray, np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray, np.ndarray],
                   c: float, gamma: float, rng: np.random.Generator, seed_per_class: int = 1) -> dict[str, Any]:
    """From a seed SVM, on ground-truth contact segments: questions (margin < ASK_MARGIN) per held-out
    demonstration and held-out accuracy before and after teaching the pool demonstrations one after the
    other (each one's ambiguous segments answered with their truth, then the incremental refit)."""
    (px, py, pg), (tx, ty, tg) = pool, test
    svm, _ = _seed_svm(px, py, c, gamma, rng, seed_per_class)

    def held_out(s: SvmArrays) -> tuple[float, float]:
        amb = _ambiguous(s, tx)
        return (float(np.mean([amb[tg == g].sum() for g in np.unique(tg)])),
                _grouped_accuracy(s, tx, ty, tg))
    before = held_out(svm)
    stream = []
    for g in np.unique(pg):
        idx = np.flatnonzero(pg == g)
        ask = idx[_ambiguous(svm, px[idx])]
        stream.append(len(ask))
        if len(ask):
            svm = svm.refit_with(px[ask], py[ask])
    after = held_out(svm)
    return {"before": before, "after": after, "answers": int(sum(stream)), "stream": stream}


def label_curve(pool_x: np.ndarray, pool_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
                test_groups: np.ndarray, c: float, gamma: float, strategy: str, budget: int,
                rng: np.random.Generator, seed_per_class: int = 1) -> list[float]:
    """Held-out accuracy after 0..budget queries: a seed of `seed_per_class` labelled segments per contact
    skill, then one segment at a time from the pool, by smallest margin ("margin") or at random ("random"),
    each followed by the incremental refit of the segment SVM."""
    if strategy not in ("margin", "random"):
        raise ValueError(f"unknown strategy {strategy!r}")
    svm, labelled = _seed_svm(pool_x, pool_y, c, gamma, rng, seed_per_class)
    acc = [_grouped_accuracy(svm, test_x, test_y, test_groups)]
    for _ in range(budget):
        left = np.flatnonzero(~labelled)
        if not len(left):
            break
        if strategy == "margin":
            _, p = calibrated(svm.ovo(pool_x[left]), svm.classes)
            top = np.sort(p, axis=1)
            k = int(left[np.argmin(top[:, -1] - top[:, -2])])
        else:
            k = int(rng.choice(left))
        labelled[k] = True
        svm = svm.refit_with(pool_x[k:k + 1], pool_y[k:k + 1])
        acc.append(_grouped_accuracy(svm, test_x, test_y, test_groups))
    return acc


def active_curve(pool: Sequence[Recording], test: Sequence[Recording], model: SegmentationModel, seed: int = 0,
                 repetitions: int = 10, budget: int = 40, answer_demos: int = 20, orders: int = 3,
                 rule: AskRule | None = None,
                 progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The label-efficiency experiment (see the module text); `pool` (unlabelled, its truth answers the
    queries) and `test` (held out) are labelled recordings, `model` gives C and gamma of the segment SVM
    and is the model before learning for the question counts; `rule` asks the questions while teaching
    (default `margin_questions`; the CLI passes the graph store's rule); the first `answer_demos` pool
    demonstrations are taught in `orders` orders (the updates depend on the order)."""
    t0 = time.perf_counter()
    say = progress or (lambda _: None)
    say("contact segments")
    px, py, pg = truth_contact_examples(pool, model.variant)
    tx, ty, tg = truth_contact_examples(test, model.variant)
    if len(np.unique(py)) < 2 or not len(ty):
        raise ValueError("the pool needs contact skills of at least two kinds and the test set some contact skills")
    c, gamma = model.segment.C, model.segment.gamma
    curves: dict[str, list[list[float]]] = {"margin": [], "random": []}
    for r in range(repetitions):
        for strategy in curves:
            rng = np.random.default_rng([seed, r])  # the same seed set for both strategies
            curves[strategy].append(label_curve(px, py, tx, ty, tg, c, gamma, strategy, budget, rng))
        say(f"repetition {r + 1}/{repetitions}")
    n_seed = len(np.unique(py))
    curve_report = {}
    for strategy, runs in curves.items():
        a = np.array(runs)
        curve_report[strategy] = {"mean": [round(float(v), 4) for v in a.mean(0)],
                                  "std": [round(float(v), 4) for v in a.std(0)]}
    full = fit_arrays(px, py, px.mean(0), np.where(px.std(0) > 0, px.std(0), 1.0), c, gamma)
    half = len(px) // 2
    order = np.random.default_rng(seed).permutation(len(px))
    gap = refit_gap(px[order[:half]], py[order[:half]], px[order[half:]], py[order[half:]], tx, c, gamma)

    seeded = [seed_questions((px, py, pg), (tx, ty, tg), c, gamma, np.random.default_rng([seed, r, 1]))
              for r in range(repetitions)]

    say("questions before learning")
    rule = rule or margin_questions
    before_test = [_segment(r, model) for r in test]
    runs = []
    for o in range(orders):  # the pool demonstrations taught in `orders` orders (the first: as given)
        order = (np.arange(min(answer_demos, len(pool))) if o == 0 else
                 np.random.default_rng([seed, o, 2]).permutation(min(answer_demos, len(pool))))
        learnt, stream, n_answers, _ = teach_stream([pool[int(i)] for i in order], model, rule)
        say(f"questions after learning ({o + 1}/{orders})")
        runs.append((learnt, stream, n_answers, question_counts([_segment(r, learnt) for r in test], rule)))
    after = {k: [r[3][k] for r in runs] for k in runs[0][3]}
    # calibration: the contact skills the given model finds in the held-out demonstrations
    calib_dec = np.concatenate([d.decision for d in before_test])
    calib_truth = [t for d in before_test for t in d.truth]
    calib_found = [s.label for d in before_test for s, _, _ in _contact_skills(d)]
    calib_margin = np.array([margin(sc) for d in before_test for _, sc, _ in _contact_skills(d)])
    return {
        "pool": {"demos": len(pool), "contact_segments": int(len(py))},
        "test": {"demos": len(test), "contact_segments": int(len(ty))},
        "svm": {"C": c, "gamma": gamma}, "seed_set": n_seed, "repetitions": repetitions,
        "labelled": list(range(n_seed, n_seed + len(curve_report["margin"]["mean"]))),
        "curves": curve_report,
        "all_pool_labelled_accuracy": round(_grouped_accuracy(full, tx, ty, tg), 4),
        "incremental_vs_full_refit": gap,
        "seed_questions": {
            "questions_per_demo_before": _mean_std([q["before"][0] for q in seeded]),
            "questions_per_demo_after": _mean_std([q["after"][0] for q in seeded]),
            "accuracy_before": _mean_std([q["before"][1] for q in seeded]),
            "accuracy_after": _mean_std([q["after"][1] for q in seeded]),
            "answers": _mean_std([q["answers"] for q in seeded])},
        "calibration": {"contact_skills": len(calib_truth), "temperature_fitted": round(
            fit_temperature(calib_dec, model.segment.classes, calib_truth), 3) if len(calib_truth) > 1 else None,
            "temperature_used": TEMPERATURE, "ask_margin": ASK_MARGIN,
            "margins": margin_table(calib_margin, np.array(calib_found) == np.array(calib_truth))},
        "questions": {"rule": "graph store" if rule is not margin_questions else "margin",
                      "answer_demos": min(answer_demos, len(pool)), "orders": orders,
                      "asked_while_teaching": [r[1] for r in runs],
                      "answers": _mean([r[2] for r in runs]),
                      "model_updates": _mean([r[0].info.get("online_updates", 0) for r in runs]),
                      "examples_learnt": _mean([r[0].info.get("online_examples", 0) for r in runs]),
                      "before": question_counts(before_test, rule),
                      "after": {k: _mean(v) for k, v in after.items()},
                      "after_std": {k: round(float(np.std(v)), 3) for k, v in after.items()}},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _mean_std(values: Sequence[float]) -> dict[str, float]:
    return {"mean": round(float(np.mean(values)), 3), "std": round(float(np.std(values)), 3)}


def plot_active(report: dict[str, Any], path: Path) -> Path:
    """The label-efficiency curves (mean and spread over the repetitions) and the questions per held-out
    demonstration before and after learning from the answers."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.7, 1.3]})
    n = np.asarray(report["labelled"])
    for strategy, colour, name in (("margin", "tab:red", "smallest margin"), ("random", "tab:blue", "random")):
        m = np.asarray(report["curves"][strategy]["mean"])
        s = np.asarray(report["curves"][strategy]["std"])
        ax.plot(n, m, color=colour, lw=2, label=f"{name} queries")
        ax.fill_between(n, m - s, m + s, color=colour, alpha=0.18, lw=0)
    ax.axhline(report["all_pool_labelled_accuracy"], color="0.4", ls="--", lw=1,
               label=f"all {report['pool']['contact_segments']} pool segments labelled")
    ax.set_xlabel("labelled contact segments")
    ax.set_ylabel("held-out accuracy (mean over demonstrations)")
    ax.set_title(f"segment SVM: {report['test']['demos']} held-out demonstrations, "
                 f"{report['repetitions']} repetitions (band: ±1 std)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    sq, q = report["seed_questions"], report["questions"]
    one = lambda v: {"mean": v, "std": 0.0}  # noqa: E731 - a single run has no spread
    acc = (q["before"]["contact_accuracy"], q["after"]["contact_accuracy"])
    groups = [(f"seed SVM, {report['seed_set']} labels\ntrue segments\nmargin rule",
               sq["questions_per_demo_before"], sq["questions_per_demo_after"],
               sq["accuracy_before"]["mean"], sq["accuracy_after"]["mean"], f"{sq['answers']['mean']:.0f}"),
              (f"given model\nfull segmenter\n{q['rule']} rule:\nlabel questions",
               one(q["before"]["label_questions_per_demo"]),
               {"mean": q["after"]["label_questions_per_demo"], "std": q["after_std"]["label_questions_per_demo"]},
               *acc, f"{q['answers']:.0f}"),
              (f"given model\nfull segmenter\n{q['rule']} rule:\nlabel + merge",
               one(q["before"]["questions_per_demo"]),
               {"mean": q["after"]["questions_per_demo"], "std": q["after_std"]["questions_per_demo"]}, *acc,
               f"{q['answers']:.0f}")]
    x = np.arange(len(groups))
    top = 0.1
    for off, k, colour, name in ((-0.2, 1, "0.6", "before"), (0.2, 2, "tab:green", "after learning the answers")):
        means = [g[k]["mean"] for g in groups]
        stds = [g[k]["std"] for g in groups]
        bx.bar(x + off, means, 0.38, yerr=[sd if sd > 0 else np.nan for sd in stds], color=colour, label=name,
               capsize=3)
        for xi, m, sd, g in zip(x, means, stds, groups, strict=True):
            bx.text(xi + off, m + sd, f"{m:.2f}\nacc {g[k + 2]:.2f}", ha="center", va="bottom", fontsize=7.5)
            top = max(top, m + sd)
    bx.set_xticks(x, [f"{g[0]}\n({g[5]} answers)" for g in groups], fontsize=7.5)
    bx.set_ylim(0, top * 1.45)
    bx.set_ylabel("questions per held-out demonstration")
    bx.set_title(f"questions before / after (margin < {report['calibration']['ask_margin']}); ±1 std over\n"
                 f"{report['repetitions']} seed sets / {q.get('orders', 1)} teaching orders", fontsize=10)
    bx.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
