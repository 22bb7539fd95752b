"""Static plots of a recording after thesis fig. 3.2: wrench, position and gripper over time, skills as bands.

`plot_recording` draws four panels sharing the time axis (force, torque, position, gripper width and
status), the ground-truth skills (or the first given segmentation) as translucent bands in the skill
colours of `shared.skills`, and one thin lane per segmentation (e.g. semantic, data-driven, combined) to
compare them. It uses matplotlib's object API with the Agg canvas, so it needs no display and leaves
pyplot's global state alone.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from shared.recording import Recording
from shared.skills import COLOURS, DISPLAY_NAMES, SKILLS

Skills = Sequence[Mapping[str, Any]]

BAND_ALPHA = 0.22
AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z
#: colours for labels outside the skill vocabulary (e.g. the phases of real data sets)
OTHER_COLOURS = ("#7f7f7f", "#bcbd22", "#17becf", "#8c564b", "#e377c2", "#aec7e8", "#c5b0d5", "#c49c94")


def skill_colour(label: str, others: dict[str, str]) -> str | tuple[float, float, float]:
    """The colour of a skill (`shared.skills.COLOURS`), or a stable fallback for any other label."""
    if label in COLOURS:
        return tuple(c / 255 for c in COLOURS[label])
    if label not in others:
        others[label] = OTHER_COLOURS[len(others) % len(OTHER_COLOURS)]
    return others[label]


def _bands(ax: Axes, skills: Skills, t0: float, others: dict[str, str]) -> None:
    for s in skills:
        ax.axvspan(s["t_start"] - t0, s["t_end"] - t0, color=skill_colour(s["label"], others),
                   alpha=BAND_ALPHA, lw=0, zorder=0)


def _lanes(ax: Axes, lanes: Mapping[str, Skills], t0: float, others: dict[str, str]) -> None:
    names = list(lanes)
    for row, name in enumerate(names):
        y = len(names) - 1 - row
        for s in lanes[name]:
            ax.broken_barh([(s["t_start"] - t0, s["t_end"] - s["t_start"])], (y + 0.1, 0.8),
                           facecolors=skill_colour(s["label"], others), edgecolors="white", linewidth=0.5)
    ax.set_ylim(0, len(names))
    ax.set_yticks([len(names) - 0.5 - i for i in range(len(names))], names, fontsize=9)
    ax.tick_params(axis="y", length=0)
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)


def _xyz(ax: Axes, t: np.ndarray, values: np.ndarray, names: Sequence[str], unit: str, title: str) -> None:
    for i, (name, colour) in enumerate(zip(names, AXIS_COLOURS, strict=True)):
        ax.plot(t, values[:, i], color=colour, lw=0.9, label=name)
    ax.set_ylabel(f"{title} [{unit}]")
    ax.legend(loc="upper right", fontsize=8, ncol=3, frameon=True, framealpha=0.8, handlelength=1.2)
    ax.grid(True, alpha=0.3, lw=0.5)


def _gripper(ax: Axes, rec: Recording, t0: float, t_end: float) -> None:
    gt, g = rec.gripper_or_default()
    # each reading holds until the next; the last one until the end of the recording
    t = np.append(gt, max(t_end, gt[-1])) - t0
    width, status = np.append(g[:, 0], g[-1, 0]), np.append(g[:, 1], g[-1, 1])
    ax.step(t, width, where="post", color="#444444", lw=1.1, label="width")
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("gripper width")
    ax.grid(True, alpha=0.3, lw=0.5)
    st = ax.twinx()
    st.step(t, status, where="post", color="#9467bd", lw=1.1, ls="--", label="status")
    st.set_ylim(-1.25, 1.25)
    st.set_yticks([-1, 0, 1], ["no object", "moving", "holding"], fontsize=8)
    handles = [*ax.get_legend_handles_labels()[0], *st.get_legend_handles_labels()[0]]
    ax.legend(handles=handles, loc="best", fontsize=8, ncol=2, framealpha=0.8, handlelength=1.5)
    if not rec.has_gripper:
        ax.text(0.01, 0.5, "no gripper data: taken as closed and holding", transform=ax.transAxes,
                fontsize=8, color="#444444", va="center")


def plot_recording(rec: Recording, path: str | os.PathLike[str],
                   segmentations: Mapping[str, Skills] | None = None, title: str | None = None) -> Path:
    """Draw `rec` to an image file (format from the suffix, e.g. .png, .svg, .pdf); return the path.

    Bands: the ground truth `rec.truth`, or the first of `segmentations` when there is none. Lanes: with
    `segmentations`, one thin strip each (plus `truth` first, if the recording has one).
    """
    path = Path(path)
    if not len(rec.ft_t) or not len(rec.pose_t):
        raise ValueError("cannot plot a recording without force/torque or pose samples")
    segmentations = dict(segmentations or {})
    bands: Skills = rec.truth or next(iter(segmentations.values()), [])
    lanes: dict[str, Skills] = {}
    if segmentations:
        lanes = ({"truth": rec.truth} if rec.truth else {}) | segmentations
    t0, t1 = rec.t0, rec.t1
    others: dict[str, str] = {}

    n_lanes = len(lanes)
    ratios = ([0.32 * n_lanes] if n_lanes else []) + [3, 3, 3, 2]
    fig = Figure(figsize=(12, 1.2 + sum(ratios) * 0.75), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(ratios), 1, sharex=True, gridspec_kw={"height_ratios": ratios})
    if n_lanes:
        _lanes(axes[0], lanes, t0, others)
        axes = axes[1:]
    f_ax, tau_ax, p_ax, g_ax = axes
    ft_t = rec.ft_t - t0
    _xyz(f_ax, ft_t, rec.ft[:, :3], ("$F_x$", "$F_y$", "$F_z$"), "N", "force")
    _xyz(tau_ax, ft_t, rec.ft[:, 3:], (r"$\tau_x$", r"$\tau_y$", r"$\tau_z$"), "Nm", "torque")
    _xyz(p_ax, rec.pose_t - t0, rec.pose[:, :3], ("x", "y", "z"), "m", "position")
    _gripper(g_ax, rec, t0, t1)
    for ax in axes:
        _bands(ax, bands, t0, others)
    g_ax.set_xlim(0, t1 - t0)
    g_ax.set_xlabel("time [s]")

    present = {s["label"] for skills in (bands, *lanes.values()) for s in skills}
    ordered = [x for x in SKILLS if x in present] + sorted(present - set(SKILLS))
    handles = [Patch(facecolor=skill_colour(x, others), alpha=1.0 if lanes else 0.5,
                     label=DISPLAY_NAMES.get(x, x)) for x in ordered]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 10), fontsize=9,
                   frameon=False)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=110)
    return path
