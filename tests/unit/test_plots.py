"""The recording plot: files are written, skills appear in their colours, bad input is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from shared.plots import plot_recording
from shared.recording import Recording
from shared.skills import COLOURS


def recording(gripper: bool = True) -> Recording:
    t = np.arange(0.0, 3.0, 0.02)
    rng = np.random.default_rng(0)
    ft = rng.normal(0, 1, (len(t), 6))
    pose = np.column_stack([np.sin(t), np.cos(t), 0.1 * t, np.tile([0.0, 1.0, 0.0, 0.0], (len(t), 1))])
    grip_t = t[::5] if gripper else np.empty(0)
    grip = np.column_stack([np.linspace(1, 0, len(grip_t)), np.ones(len(grip_t))])
    truth = [{"label": "move", "t_start": 0.0, "t_end": 1.0},
             {"label": "press", "t_start": 1.0, "t_end": 2.98}]
    return Recording(t, ft, t.copy(), pose, grip_t, grip, truth=truth)


def pixels(path: Path) -> set[tuple[int, int, int]]:
    image = (imread(path)[..., :3] * 255).round().astype(int)
    return set(map(tuple, image.reshape(-1, 3)))


@pytest.mark.slow
def test_plot_with_segmentation_lanes_shows_the_skill_colours(tmp_path: Path) -> None:
    def lane(second: str) -> list[dict[str, object]]:
        return [{"label": "move", "t_start": 0.0, "t_end": 1.1},
                {"label": second, "t_start": 1.1, "t_end": 2.9}]

    lanes = {"semantic": lane("contact"), "combined": lane("slide")}
    out = plot_recording(recording(), tmp_path / "lanes.png", segmentations=lanes, title="unit")
    assert out == tmp_path / "lanes.png"
    seen = pixels(out)
    for label in ("move", "press", "slide", "contact"):  # lanes are opaque: their exact colours show
        assert COLOURS[label] in seen, label
    assert COLOURS["peg_in_hole"] not in seen


def test_plot_without_gripper_or_lanes(tmp_path: Path) -> None:
    out = plot_recording(recording(gripper=False), tmp_path / "plain.svg")
    text = out.read_text()
    assert text.startswith("<?xml") and "no gripper data" in text


@pytest.mark.slow
def test_plot_of_unknown_labels_uses_fallback_colours(tmp_path: Path) -> None:
    rec = recording()
    rec.truth = [{"label": "phase1", "t_start": 0.0, "t_end": 2.0}]
    out = plot_recording(rec, tmp_path / "phases.svg")
    assert "phase1" in out.read_text()


def test_plot_of_an_empty_recording_is_refused(tmp_path: Path) -> None:
    empty = Recording(*(np.empty(0),) * 6)
    with pytest.raises(ValueError, match="without force/torque or pose"):
        plot_recording(empty, tmp_path / "x.png")
