"""Per-skill motion learning (thesis section 4.1 after [WEL20]): a GMM over time-indexed pose and contact
force, Gaussian mixture regression (GMR) for the reference; pure (no network, no simulator).

The samples a stored skill carries (`skills/<index>`: raw ft, pose, gripper and the tool) are split into
demonstrations at time gaps (a merged skill holds several), each resampled to 50 Hz, its time normalised to
s in [0, 1], the tool weight removed from the wrench and the force turned into the base frame. One
`sklearn.mixture.GaussianMixture` is fitted to all of them together (demonstrations and the robot's replays
alike; a contact skill's replay pushing where the demonstrations did, `pushed_as_shown`) in standardised
coordinates, one mixture per group of dimensions (position, orientation, force) and per `PIECE_S` of the
skill (`PiecewiseTimeModel`: a long skill's pieces blended where they overlap), its number of components
chosen by BIC. GMR conditions the mixtures on s and gives the reference pose (and, for
contact skills, the force the environment exerts on the tool).

The reference is anchored at its ends: a mixture's regression is smoothest, and least faithful, at the ends
of its time range (a Move that starts with a quick lift off a surface came out 8 mm low at s = 0), while the
ends are where a skill meets its neighbours, often on a surface. So the demonstrations' mean start and end
(pose and force) replace the regression's there, the correction fading out over `END_FADE_S`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from shared import skills as sk
from shared.physics import min_jerk, rotation_matrices, tool_weight_wrench
from shared.recording import Recording

log = logging.getLogger(__name__)

RATE_HZ = 50.0
#: samples further apart than this belong to different demonstrations (a merged skill)
DEMO_GAP_S = 0.1
#: the largest number of mixture components BIC chooses from
MAX_COMPONENTS = 10
#: fewest samples per component (BIC tries no more components than the samples allow)
SAMPLES_PER_COMPONENT = 8
#: BIC search stops after this many components in a row without a lower BIC
BIC_PATIENCE = 4
#: regularisation of the covariances, in standardised units
REG_COVAR = 1e-4
#: smallest spread used to standardise a dimension: position m, quaternion, force N
SCALE_FLOOR = {"pos": 2e-3, "quat": 2e-3, "force": 0.2}
#: a sample is in contact when the contact force exceeds this (N); the demonstrated force is averaged there
CONTACT_FORCE_N = 2.0
#: a skill longer than this (s) is regressed in pieces of at most this long, one mixture each (`PiecewiseTimeModel`)
PIECE_S = 2.0
#: neighbouring pieces share this share of a piece's length at each side, where one blends into the next
PIECE_OVERLAP = 0.25
#: the reference's correction to the demonstrated start and end fades out over this long (s; at most half the skill)
END_FADE_S = 0.4
#: gripper command of each gripper skill
GRIPPER_COMMAND = {sk.PICK: "close", sk.CLOSE_GRIPPER: "close", sk.PLACE: "open", sk.OPEN_GRIPPER: "open"}


class LearningError(ValueError):
    """A skill that cannot be learned (no samples, too few, malformed); the message says which and why."""


@dataclass
class Demo:
    """One demonstration (or replay) of a skill on a 50 Hz grid, time from its start."""

    t: np.ndarray  # (n,) s
    pose: np.ndarray  # (n, 7) [x, y, z, qw, qx, qy, qz], base frame
    force: np.ndarray  # (n, 3) contact force on the tool (tool weight removed), base frame
    status: np.ndarray  # (n,) gripper status -1/0/1

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) > 1 else 0.0


def _hold(t: np.ndarray, st: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x[np.clip(np.searchsorted(st, t, side="right") - 1, 0, len(st) - 1)]


def align_quats(q: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
    """Unit quaternions flipped into the hemisphere of `ref` (default: the first), so they can be averaged."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    ref = q[0] if ref is None else np.asarray(ref, float)
    return np.where((q @ ref < 0)[:, None], -q, q)


def contact_force(ft: np.ndarray, quat: np.ndarray, tool: dict[str, Any] | None) -> np.ndarray:
    """(n, 3) contact force on the tool in the base frame: raw reading minus the tool's weight, rotated."""
    mass = float(tool["mass"]) if tool else 0.0
    com = np.asarray(tool["com"] if tool else [0.0, 0.0, 0.0], float)
    n = len(ft)
    w = ft - tool_weight_wrench(quat, np.full(n, mass), np.tile(com, (n, 1)))
    return np.einsum("nij,nj->ni", rotation_matrices(quat), w[:, :3])


def demos_from_samples(rec: Recording, gap_s: float = DEMO_GAP_S) -> list[Demo]:
    """The demonstrations in one skill's samples: split where the pose stream has a gap, on a 50 Hz grid."""
    if len(rec.pose_t) < 2 or len(rec.ft_t) < 2:
        raise LearningError(f"too few samples ({len(rec.pose_t)} poses, {len(rec.ft_t)} wrenches)")
    tool = rec.tools[0][1] if rec.tools else None
    cuts = np.flatnonzero(np.diff(rec.pose_t) > gap_s) + 1
    demos = []
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(rec.pose_t)], strict=True):
        pt, pose = rec.pose_t[lo:hi], rec.pose[lo:hi]
        if len(pt) < 2 or pt[-1] - pt[0] < 2 / RATE_HZ:
            continue
        t = pt[0] + np.arange(int((pt[-1] - pt[0]) * RATE_HZ) + 1) / RATE_HZ
        pos = np.stack([np.interp(t, pt, pose[:, i]) for i in range(3)], 1)
        q = align_quats(pose[:, 3:])
        quat = np.stack([np.interp(t, pt, q[:, i]) for i in range(4)], 1)
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        inside = (rec.ft_t >= pt[0] - gap_s) & (rec.ft_t <= pt[-1] + gap_s)
        if inside.sum() < 2:
            continue
        ft = np.stack([np.interp(t, rec.ft_t[inside], rec.ft[inside, i]) for i in range(6)], 1)
        status = (_hold(t, rec.grip_t, rec.grip[:, 1]) if len(rec.grip_t) else np.ones(len(t)))
        demos.append(Demo(t - t[0], np.concatenate([pos, quat], 1), contact_force(ft, quat, tool), status))
    if not demos:
        raise LearningError("no stretch of samples long enough to learn from")
    return demos


# ---- Gaussian mixture regression ---------------------------------------------------------------------
@dataclass
class Mixture:
    """A Gaussian mixture's parameters: weights (k,), means (k, d), covariances (k, d, d)."""

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray

    @classmethod
    def from_sklearn(cls, gmm: GaussianMixture) -> Mixture:
        return cls(gmm.weights_.copy(), gmm.means_.copy(), gmm.covariances_.copy())


def gmr(mix: Mixture, x: np.ndarray, in_dims: Sequence[int] = (0,)) -> tuple[np.ndarray, np.ndarray]:
    """Condition the mixture on the inputs: E[y | x] (m, d_out) and Cov[y | x] (m, d_out, d_out).

    `x` is (m,) or (m, d_in) for the dimensions `in_dims`; y are all other dimensions, in order. Each
    component gives the Gaussian conditional mu_o + S_oi S_ii^-1 (x - mu_i) with covariance
    S_oo - S_oi S_ii^-1 S_io; the responsibilities h_k(x) ~ w_k N(x; mu_i, S_ii) weight them (law of
    total expectation and variance).
    """
    x = np.asarray(x, float).reshape(len(x), -1)
    d = mix.means.shape[1]
    i_dims = np.asarray(in_dims)
    o_dims = np.setdiff1d(np.arange(d), i_dims)
    mu_i, mu_o = mix.means[:, i_dims], mix.means[:, o_dims]
    s_ii = mix.covariances[:, i_dims[:, None], i_dims]
    s_oi = mix.covariances[:, o_dims[:, None], i_dims]
    s_oo = mix.covariances[:, o_dims[:, None], o_dims]
    inv_ii = np.linalg.inv(s_ii)  # (k, di, di)
    diff = x[:, None, :] - mu_i[None]  # (m, k, di)
    maha = np.einsum("mki,kij,mkj->mk", diff, inv_ii, diff)
    _, logdet = np.linalg.slogdet(s_ii)
    log_h = np.log(mix.weights)[None] - 0.5 * (maha + logdet[None] + len(i_dims) * np.log(2 * np.pi))
    log_h -= log_h.max(axis=1, keepdims=True)
    h = np.exp(log_h)
    h /= h.sum(axis=1, keepdims=True)  # (m, k)
    gain = np.einsum("koi,kij->koj", s_oi, inv_ii)  # (k, do, di)
    cond_mu = mu_o[None] + np.einsum("koj,mkj->mko", gain, diff)  # (m, k, do)
    mean = np.einsum("mk,mko->mo", h, cond_mu)
    cond_cov = s_oo - np.einsum("koj,kpj->kop", gain, s_oi)  # (k, do, do)
    dev = cond_mu - mean[:, None]
    cov = np.einsum("mk,kop->mop", h, cond_cov) + np.einsum("mk,mko,mkp->mop", h, dev, dev)
    return mean, cov


def fit_bic(x: np.ndarray, max_components: int = MAX_COMPONENTS, seed: int = 0) -> tuple[GaussianMixture, list[float]]:
    """The full-covariance GMM with the lowest BIC among 1..max_components components (searched upwards,
    stopping once BIC rose `BIC_PATIENCE` times in a row), and the BICs tried."""
    k_max = int(max(1, min(max_components, len(x) // SAMPLES_PER_COMPONENT)))
    best: GaussianMixture | None = None
    bics: list[float] = []
    for k in range(1, k_max + 1):
        gmm = GaussianMixture(k, covariance_type="full", reg_covar=REG_COVAR, random_state=seed, n_init=1,
                              init_params="kmeans", max_iter=200)
        with threadpool_limits(1):  # tiny matrices: BLAS threads only contend (100x slower on a busy machine)
            gmm.fit(x)
        bics.append(float(gmm.bic(x)))
        if best is None or bics[-1] < min(bics[:-1]):
            best = gmm
        elif k - int(np.argmin(bics)) - 1 >= BIC_PATIENCE:
            break  # BIC rose for BIC_PATIENCE more components in a row: more will not help
    assert best is not None
    return best, bics


# ---- a learned skill ---------------------------------------------------------------------------------
def skill_kind(label: str) -> str:
    """'gripper', 'contact', 'handover' or 'motion': what the executor reproduces besides the path.

    A User Interaction is the person's push (thesis table 3.1), which the robot cannot reproduce into free
    space: it is a hand-over, the robot holding softly where the skill began until the person says done."""
    if label in sk.GRIPPER_SKILLS:
        return "gripper"
    if label == sk.USER:
        return "handover"
    return "contact" if label in sk.CONTACT_SKILLS else "motion"


@dataclass
class TimeModel:
    """One group of dimensions (position, orientation or force) against normalised time s: the mixture
    over [s, y...] in standardised coordinates, how to unscale it, and the BICs of the search."""

    mixture: Mixture
    centre: np.ndarray  # (1 + d,) mean per dimension
    scale: np.ndarray  # (1 + d,) spread per dimension
    bics: list[float]

    @property
    def n_components(self) -> int:
        return len(self.mixture.weights)

    @classmethod
    def fit(cls, s: np.ndarray, y: np.ndarray, floor: float, max_components: int, seed: int) -> TimeModel:
        x = np.column_stack([s, y])
        centre = x.mean(0)
        scale = np.maximum(x.std(0), np.r_[1e-3, np.full(y.shape[1], floor)])
        gmm, bics = fit_bic((x - centre) / scale, max_components, seed)
        return cls(Mixture.from_sklearn(gmm), centre, scale, bics)

    def predict(self, s: np.ndarray) -> np.ndarray:
        """GMR: E[y | s] (m, d)."""
        mean, _ = gmr(self.mixture, (np.asarray(s, float) - self.centre[0]) / self.scale[0])
        return mean * self.scale[1:] + self.centre[1:]


@dataclass
class PiecewiseTimeModel:
    """One group of dimensions against normalised time s, regressed by a `TimeModel` per piece of the skill's
    time, neighbours blended (minimum jerk) where they overlap.

    One mixture's regression blurs in time by about its components' spread in s: over a long skill BIC settles
    at 10-11 components (more cost more than they explain), so each covers half a second or more of a 5 s
    Move, and the onsets of a quick lift after a pause came out 1 cm off the one demonstration they were
    learned from (a merged skill's parts, issue 21). Pieces of at most `PIECE_S` give each second of the
    skill the components one mixture gives a short skill."""

    pieces: list[TimeModel]
    edges: np.ndarray  # (len(pieces) + 1,) normalised times of the pieces' cores, 0 .. 1
    overlap: float  # normalised time each piece reaches into its neighbours

    @property
    def n_components(self) -> int:
        return sum(p.n_components for p in self.pieces)

    @property
    def bics(self) -> list[float]:
        return [b for p in self.pieces for b in p.bics]

    @classmethod
    def fit(cls, s: np.ndarray, y: np.ndarray, floor: float, max_components: int, seed: int,
            duration: float) -> PiecewiseTimeModel | TimeModel:
        """A piecewise model of a skill of `duration` s (a single `TimeModel` when it needs one piece)."""
        n = int(np.ceil(duration / PIECE_S - 1e-9))
        if n <= 1:
            return TimeModel.fit(s, y, floor, max_components, seed)
        edges = np.linspace(0.0, 1.0, n + 1)
        overlap = PIECE_OVERLAP / n
        pieces = [TimeModel.fit(s[m], y[m], floor, max_components, seed)
                  for a, b in zip(edges[:-1], edges[1:], strict=True)
                  for m in [(s >= a - overlap) & (s <= b + overlap)]]
        return cls(pieces, edges, overlap)

    def predict(self, s: np.ndarray) -> np.ndarray:
        """E[y | s] (m, d): each piece's GMR in its core, blended from one piece to the next across the
        overlap around their common edge."""
        s = np.asarray(s, float)
        out = self.pieces[0].predict(s)
        for k, piece in enumerate(self.pieces[1:], start=1):
            w = min_jerk((s - (self.edges[k] - self.overlap)) / (2 * self.overlap))
            near = w > 0
            if near.any():
                out[near] = (1 - w[near, None]) * out[near] + w[near, None] * piece.predict(s[near])
        return out


def end_weights(s: np.ndarray, fade: float) -> tuple[np.ndarray, np.ndarray]:
    """Weights (m,) of the start and of the end correction at normalised times s: 1 at their end, fading
    smoothly (minimum jerk) to 0 over `fade` of normalised time (at most 0.5)."""
    fade = float(np.clip(fade, 1e-6, 0.5))
    return 1.0 - min_jerk(s / fade), 1.0 - min_jerk((1.0 - s) / fade)


@dataclass
class LearnedSkill:
    """What the executor knows of one skill: a GMM per group of dimensions (a group's own BIC decides its
    components, so a still orientation costs no parameters that a curved path needs)."""

    label: str
    kind: str  # gripper / contact / motion / handover
    duration: float  # s, mean of the demonstrations'
    #: "pos" (x, y, z), "quat" (qw, qx, qy, qz), "force" (contact skills)
    models: dict[str, TimeModel | PiecewiseTimeModel]
    n_demos: int
    force_mean: float  # N, demonstrated mean contact force where in contact (0 when never in contact)
    force_peak: float  # N, demonstrated largest contact force
    gripper: str | None = None  # "open" / "close" for gripper skills
    #: per group: the demonstrations' mean first and last value (the reference is anchored there)
    ends: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_components(self) -> int:
        """Components of the path's mixture."""
        return self.models["pos"].n_components

    @property
    def has_force(self) -> bool:
        return "force" in self.models

    def predict(self, group: str, s: np.ndarray) -> np.ndarray:
        """One group's GMR at normalised times s (m,), anchored at the demonstrated start and end."""
        y = self.models[group].predict(s)
        if group in self.ends:
            start, end = self.ends[group]
            g0, g1 = self.models[group].predict(np.array([0.0, 1.0]))
            w0, w1 = end_weights(s, END_FADE_S / max(self.duration, 1e-9))
            y = y + w0[:, None] * (start - g0) + w1[:, None] * (end - g1)
        return y

    def reference(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference at normalised times s (m,): pose (m, 7) with unit quaternions, contact force (m, 3)."""
        s = np.clip(np.asarray(s, float), 0.0, 1.0)
        quat = self.predict("quat", s)
        pose = np.column_stack([self.predict("pos", s), quat / np.linalg.norm(quat, axis=1, keepdims=True)])
        force = self.predict("force", s) if self.has_force else np.zeros((len(s), 3))
        return pose, force


def learn_skill(label: str, demos: Sequence[Demo], seed: int = 0,
                max_components: int = MAX_COMPONENTS) -> LearnedSkill:
    """Fit the skill's GMMs (components by BIC) to all its demonstrations together, time-normalised."""
    sk.check_label(label)
    demos = [d for d in demos if len(d.t) >= 3]
    if not demos:
        raise LearningError(f"{label}: no demonstration with at least 3 samples")
    kind = skill_kind(label)
    quat_ref = demos[0].pose[0, 3:]
    duration = float(np.mean([d.duration for d in demos]))
    # time-normalised: every demonstration resampled to the same number of samples, so each counts alike
    grid = np.linspace(0.0, 1.0, max(3, int(round(duration * RATE_HZ)) + 1))
    s = np.tile(grid, len(demos))

    def stack(values: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([np.column_stack([np.interp(grid, d.t / max(d.t[-1], 1e-9), v[:, i])
                                                for i in range(v.shape[1])])
                               for d, v in zip(demos, values, strict=True)])

    groups = {"pos": stack([d.pose[:, :3] for d in demos]),
              "quat": stack([align_quats(d.pose[:, 3:], quat_ref) for d in demos])}
    if kind == "contact":
        groups["force"] = stack([d.force for d in demos])
    models = {g: PiecewiseTimeModel.fit(s, y, SCALE_FLOOR[g], max_components, seed, duration)
              for g, y in groups.items()}
    per_demo = len(grid)
    ends = {g: (y[::per_demo].mean(0), y[per_demo - 1::per_demo].mean(0)) for g, y in groups.items()}
    force = np.concatenate([np.linalg.norm(d.force, axis=1) for d in demos])
    touching = force[force > CONTACT_FORCE_N]
    return LearnedSkill(
        label=label, kind=kind, duration=duration, models=models,
        n_demos=len(demos), force_mean=float(touching.mean()) if len(touching) else 0.0,
        force_peak=float(force.max()), gripper=GRIPPER_COMMAND.get(label), ends=ends)


def pushed_as_shown(replay: Demo, demos: Sequence[Demo], floor: float = CONTACT_FORCE_N) -> Demo:
    """A replay of a contact skill with its contact force turned to point where the demonstrations' mean force
    pointed at the same share of the skill (its magnitude kept), where both push harder than `floor`.

    The replay teaches how hard the robot must push to press as the person did; the direction is the
    person's. The force the sensor reads across the push is mostly the reaction of whatever holds the tool
    there (the person's hand, then the robot's stiffness and its feed-forward of that very reading): learned
    from demonstration and replay as read, it grew with each pass (a Press on a loose part: 2 N across the
    push shown, 5 N in the replay, 3.5 N fed forward, read as a Slide in the execution)."""
    s_r = (replay.t - replay.t[0]) / max(replay.duration, 1e-9)
    mean = np.zeros((len(s_r), 3))
    for d in demos:
        s_d = (d.t - d.t[0]) / max(d.duration, 1e-9)
        mean += np.column_stack([np.interp(s_r, s_d, d.force[:, k]) for k in range(3)]) / len(demos)
    norm_d, norm_r = np.linalg.norm(mean, axis=1), np.linalg.norm(replay.force, axis=1)
    ok = (norm_d > floor) & (norm_r > floor)
    force = replay.force.copy()
    force[ok] = mean[ok] / norm_d[ok, None] * norm_r[ok, None]
    return replace(replay, force=force)


def learn_parts(label: str, samples: Recording, seed: int = 0) -> list[LearnedSkill]:
    """A stored skill as the parts it was taught in, in order, each learned on its own.

    A skill's samples are one stretch per demonstration: a skill merged across two demonstrations (RELOAD,
    or a merge answer) holds the end of one and the start of the next, with the gap between them. The thesis
    executes a merged skill as one continuous execution of its parts (section 4.4), so the parts are
    reproduced one after the other, never averaged into a motion nobody taught; the plan joins them at the
    seam. A gripper skill's command comes once, at the end of its last part. A hand-over (User Interaction)
    is handed over once, where its first part began: it is its first part alone."""
    demos = demos_from_samples(samples)
    if skill_kind(label) == "handover":
        demos = demos[:1]
    parts = [learn_skill(label, [demo], seed) for demo in demos]
    return [replace(p, kind="motion", gripper=None) if p.kind == "gripper" else p for p in parts[:-1]] + parts[-1:]
