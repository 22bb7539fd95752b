"""Tool estimation from the wrench: the static least squares on synthetic wrenches with known answers,
recognition in the registry, an unknown tool, and the change of payload in a simulated stamping demo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.sensor_sim.cell import tool_wrench
from services.tool_estimator.estimation import (
    GRAVITY_BASE,
    TARED,
    LoadEstimate,
    NotIdentifiable,
    StillWindows,
    _weight_consensus,
    estimate_tool_spans,
    fit_static,
)
from services.tool_estimator.registry import (
    UNKNOWN,
    RegisteredTool,
    add_tool,
    announcements,
    load_registry,
    recognise,
    save_registry,
    tool_message,
)
from shared import keys
from shared.physics import rotation_matrices
from shared.schema import validate

MASS, COM = 1.07, np.array([0.0072, -0.003, 0.0445])
BIAS = np.array([0.4, -0.3, 0.8, 0.02, -0.015, 0.01])


def _tilted(rng: np.random.Generator, n: int, max_tilt_deg: float) -> np.ndarray:
    """Unit quaternions of a downward tool tilted up to max_tilt about random horizontal axes."""
    down = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: tool z down
    axis = rng.normal(size=(n, 3)) * [1, 1, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, n))
    tilt = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * axis], axis=1)
    w1, v1 = tilt[:, 0], tilt[:, 1:]
    w2, v2 = down[0], down[1:]
    return np.concatenate([(w1 * w2 - v1 @ v2)[:, None], w1[:, None] * v2 + w2 * v1 + np.cross(v1, v2)], 1)


def _windows(q: np.ndarray, mass: float, com: np.ndarray, bias: np.ndarray, noise: tuple[float, float],
             rng: np.random.Generator, span: np.ndarray | None = None) -> StillWindows:
    g = np.einsum("nji,j->ni", rotation_matrices(q), GRAVITY_BASE)
    w = np.array([tool_wrench(qi, mass, com) for qi in q]) + bias
    w += rng.normal(size=w.shape) * np.repeat(noise, 3)
    return StillWindows(np.arange(len(q), dtype=float), g, w, np.zeros(len(q), int) if span is None else span)


def test_calibration_fit_recovers_mass_com_and_bias_with_honest_uncertainty() -> None:
    rng = np.random.default_rng(3)
    win = _windows(_tilted(rng, 16, 30.0), MASS, COM, BIAS, (0.01, 0.001), rng)
    fit = fit_static(win)
    load = fit.loads[0]
    assert abs(load.mass - MASS) < 0.005
    assert np.linalg.norm(load.com - COM) < 0.001
    assert np.all(np.abs(fit.bias - BIAS) < [0.03] * 3 + [0.002] * 3)
    assert abs(load.mass - MASS) < 4 * load.mass_std
    assert np.all(np.abs(load.com - COM) < 4 * load.com_std + 1e-5)
    assert 0.005 < fit.residual_std[0] < 0.02


def test_noise_free_fit_is_exact() -> None:
    rng = np.random.default_rng(0)
    fit = fit_static(_windows(_tilted(rng, 8, 25.0), MASS, COM, BIAS, (0.0, 0.0), rng), reject_outliers=False)
    assert fit.loads[0].mass == pytest.approx(MASS, abs=1e-9)
    np.testing.assert_allclose(fit.loads[0].com, COM, atol=1e-9)
    np.testing.assert_allclose(fit.bias, BIAS, atol=1e-9)


def test_similar_orientations_are_reported_not_estimated() -> None:
    rng = np.random.default_rng(1)
    win = _windows(_tilted(rng, 12, 0.01), MASS, COM, BIAS, (0.01, 0.001), rng)
    with pytest.raises(NotIdentifiable, match="condition number"):
        fit_static(win)


def test_prior_fills_what_orientations_do_not_tell_and_says_so() -> None:
    """Nearly level poses with a tared sensor: the mass and the lateral com are found, the com along
    gravity is not, and its standard deviation says so."""
    rng = np.random.default_rng(2)
    win = _windows(_tilted(rng, 12, 0.5), MASS, COM, np.zeros(6), (0.01, 0.001), rng)
    load = fit_static(win, TARED).loads[0]
    assert abs(load.mass / MASS - 1) < 0.01
    assert np.all(np.abs(load.com[:2] - COM[:2]) < 0.001)
    assert load.com_std[2] > 0.005 > max(load.com_std[:2])  # 5 mm: the goal's tolerance
    assert load.com_std[2] > 10 * max(load.com_std[:2])


def test_contact_windows_are_rejected() -> None:
    rng = np.random.default_rng(4)
    win = _windows(_tilted(rng, 14, 25.0), MASS, COM, BIAS, (0.01, 0.001), rng)
    wrench = win.wrench.copy()
    wrench[[5, 9], 2] -= 6.0  # a press pushing up on the tool
    wrench[[5, 9], 3] += 0.3
    fit = fit_static(StillWindows(win.t, win.gravity, wrench, win.span))
    assert fit.n_outliers == 2
    assert abs(fit.loads[0].mass - MASS) < 0.005


def test_a_press_before_any_rest_is_not_taken_for_the_payload() -> None:
    """After a Pick the person may press at once: the first still windows of the span push the tool up so
    hard that the apparent mass is negative; the free-space windows after it are the payload."""
    rng = np.random.default_rng(6)
    win = _windows(_tilted(rng, 14, 20.0), MASS, COM, BIAS * 0.1, (0.01, 0.001), rng)
    wrench = win.wrench.copy()
    wrench[:5, 2] -= 2.2 * MASS * 9.81  # five windows of one long press (pushing up), first in time
    wrench[:5, 3] -= 0.2
    fit = fit_static(StillWindows(win.t, win.gravity, wrench, win.span), TARED)
    assert fit.n_outliers == 5
    assert abs(fit.loads[0].mass - MASS) < 0.01


def test_two_spans_share_one_bias() -> None:
    rng = np.random.default_rng(5)
    q = _tilted(rng, 20, 25.0)
    a = _windows(q[:10], MASS, COM, BIAS, (0.01, 0.001), rng)
    b = _windows(q[10:], MASS + 0.17, COM + [0, 0, 0.02], BIAS, (0.01, 0.001), rng)
    win = StillWindows(np.r_[a.t, b.t + 10], np.r_[a.gravity, b.gravity], np.r_[a.wrench, b.wrench],
                       np.r_[np.zeros(10, int), np.ones(10, int)])
    fit = fit_static(win)
    assert [round(x.mass, 2) for x in fit.loads] == [1.07, 1.24]


REGISTRY = [RegisteredTool("gripper", 0.85, (0.0, 0.0, 0.0482)),
            RegisteredTool("gripper+camera", 1.07, (0.0072, 0.0, 0.0445)),
            RegisteredTool("light-gripper", 0.62, (0.0, 0.0, 0.0513))]


def _load(mass: float, com: tuple[float, float, float], std: float = 0.005) -> LoadEstimate:
    return LoadEstimate(mass, np.array(com), std, np.full(3, 0.001), 10)


def test_recognition_among_registry_tools() -> None:
    assert recognise(_load(1.068, (0.0068, 0.0004, 0.0449)), REGISTRY).name == "gripper+camera"
    assert recognise(_load(0.623, (0.0, -0.0003, 0.0505)), REGISTRY).name == "light-gripper"


def test_unknown_tool_is_offered_for_naming_and_then_recognised(tmp_path) -> None:
    changer = _load(1.55, (0.0106, -0.0089, 0.0463))
    assert recognise(changer, REGISTRY).name == UNKNOWN
    assert recognise(_load(0.85, (0.0, 0.0, 0.08)), REGISTRY).name == UNKNOWN  # same mass, com elsewhere
    path = save_registry(add_tool(REGISTRY, "tool-changer", changer), tmp_path / "tools.json")
    again = load_registry(path)
    assert recognise(_load(1.553, (0.0101, -0.0092, 0.0466)), again).name == "tool-changer"
    with pytest.raises(ValueError, match="already"):
        add_tool(again, "tool-changer", changer)


def test_bad_registry_file_is_a_clear_error(tmp_path) -> None:
    p = tmp_path / "tools.json"
    p.write_text(json.dumps([{"name": "x", "mass": -1, "com": [0, 0, 0]}]))
    with pytest.raises(ValueError, match="positive mass"):
        load_registry(p)


def test_tool_message_is_a_valid_robot_tool_payload() -> None:
    msg = tool_message(_load(0.85, (0.0, 0.0, 0.048)), "gripper", t=1.5)
    assert validate(keys.ROBOT_TOOL, msg) == msg
    assert msg["source"] == "estimated" and len(msg["com_std"]) == 3


@pytest.mark.slow
def test_change_of_tool_in_a_stamping_demo() -> None:
    """gripper -> gripper+stamp after the Pick -> gripper after the Place, as the simulator announced."""
    from services.sensor_sim.simulate import simulate
    rec = simulate("stamping", 0, tool="gripper")
    truth = sorted(rec.tools, key=lambda x: x[0])
    assert [t["name"] for _, t in truth] == ["gripper", "gripper+stamp", "gripper"]
    _, spans = estimate_tool_spans(rec)
    msgs = announcements(spans, REGISTRY)
    assert len(spans) == 3
    for s, (t, _) in zip(spans[1:], truth[1:], strict=True):
        assert abs(s.t_start - t) < 0.05  # where the fingers closed on the stamp, and where they opened
    for s, (_, tool) in zip(spans, truth, strict=True):
        assert abs(s.load.mass / tool["mass"] - 1) < 0.03
    assert [m["name"] for _, m in msgs] == ["gripper", UNKNOWN, "gripper"]


def test_the_consensus_settles_on_the_free_still_moments():
    """A held payload of 1.02 kg: the first still moment comes before the object has left the table (0.97
    kg), one set-down moment reads 1.004, two presses push the force through zero, the other moments agree
    on 1.02. The free moments are kept (the set-down close to them too), the first one and the presses not;
    the first moment of a span is still the reference when it is free and most windows are a contact."""
    def windows(masses: list[float]) -> StillWindows:
        n = len(masses)
        g = np.tile([0.0, 0.0, -9.81], (n, 1))
        w = np.zeros((n, 6))
        w[:, 2] = -9.81 * np.asarray(masses)
        return StillWindows(np.arange(n, dtype=float), g, w, np.zeros(n, int))

    masses = [0.969, 1.022, 1.024, -0.71, -0.76, 1.021, 1.023, 1.004, 1.025]
    assert _weight_consensus(windows(masses)).tolist() == [m > 1.0 for m in masses]
    # a Peg-in-hole held down: most still moments in contact (0.6 kg apparent), the free one first
    peg = [1.02, 1.021, 0.61, 0.6, 0.62, 0.6, 0.61]
    assert _weight_consensus(windows(peg)).tolist() == [m > 1.0 for m in peg]
