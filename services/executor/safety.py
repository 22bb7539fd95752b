"""The executor's safety limits (ARCHITECTURE.md section 9) and the checks that refuse a motion; pure.

A planned stream of targets is checked as a whole before the robot moves (workspace box, tool speed from
one target to the next, feed-forward force); while running, every command is checked again and the
measured contact force is watched: above `free_force` outside planned contact skills, or above a contact
skill's own allowance, the executor stops. Each refusal is a `SafetyError` whose text says what and where.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class SafetyError(ValueError):
    """A command or plan outside the limits, or a measurement that makes the executor stop."""


class ForceLimitError(SafetyError):
    """The measured contact force is above what the running skill allows."""


@dataclass(frozen=True)
class Limits:
    """The limits one execution runs under; each field: meaning and unit."""

    workspace_lo: tuple[float, float, float] = (0.05, -0.45, -0.01)  # m, tool-centre targets allowed (box)
    workspace_hi: tuple[float, float, float] = (0.85, 0.45, 0.55)
    max_speed: float = 1.7  # m/s, tool speed in normal mode
    reduced_speed: float = 0.25  # m/s, tool speed in reduced mode
    reduced: bool = False  # reduced mode (a person may be near the robot)
    max_angular_speed: float = 3.0  # rad/s, tool rotation speed
    free_force: float = 20.0  # N, contact force that stops the robot outside planned contact skills
    contact_margin: float = 1.5  # a contact skill may reach this times its demonstrated peak force
    max_contact_force: float = 60.0  # N, never more, whatever was demonstrated
    # s without robot/ft before the executor stops: with its 10 ms tick and the send, the hold goes out within
    # 100 ms of the last sample (measured 107 ms median with 0.1)
    watchdog_s: float = 0.085

    @property
    def speed(self) -> float:
        return self.reduced_speed if self.reduced else self.max_speed

    def allowed_force(self, contact: bool, demonstrated_peak: float = 0.0) -> float:
        """The contact force above which the robot is stopped, for a skill with or without planned contact."""
        if not contact:
            return self.free_force
        return min(self.max_contact_force, max(self.free_force, self.contact_margin * demonstrated_peak))


def check_workspace(p: np.ndarray, limits: Limits, what: str = "target") -> None:
    """Refuse positions (3,) or (n, 3) outside the workspace box."""
    p = np.atleast_2d(np.asarray(p, float))
    lo, hi = np.array(limits.workspace_lo), np.array(limits.workspace_hi)
    bad = np.flatnonzero(np.any((p < lo) | (p > hi), axis=1))
    if len(bad):
        x = p[bad[0]]
        raise SafetyError(f"{what} p={np.round(x, 4).tolist()} is outside the workspace "
                          f"{list(limits.workspace_lo)}..{list(limits.workspace_hi)} m")


def _angles(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    dot = np.clip(np.abs(np.sum(q0 * q1, axis=-1)), 0.0, 1.0)
    return 2 * np.arccos(dot)


def check_speeds(t: np.ndarray, pose: np.ndarray, limits: Limits, what: str = "targets") -> None:
    """Refuse a stream of targets (times (n,), poses (n, 7)) that moves the tool faster than allowed."""
    t = np.asarray(t, float)
    pose = np.asarray(pose, float)
    if len(t) < 2:
        return
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise SafetyError(f"{what}: target times must increase")
    v = np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) / dt
    w = _angles(pose[:-1, 3:], pose[1:, 3:]) / dt
    i = int(np.argmax(v))
    if v[i] > limits.speed * (1 + 1e-6):
        mode = "reduced" if limits.reduced else "normal"
        raise SafetyError(f"{what} move the tool at {v[i]:.3g} m/s at t={t[i]:.2f} s; the {mode}-mode limit is "
                          f"{limits.speed:g} m/s")
    j = int(np.argmax(w))
    if w[j] > limits.max_angular_speed * (1 + 1e-6):
        raise SafetyError(f"{what} turn the tool at {w[j]:.3g} rad/s at t={t[j]:.2f} s; the limit is "
                          f"{limits.max_angular_speed:g} rad/s")


def check_step(p_prev: np.ndarray, q_prev: np.ndarray, p: np.ndarray, q: np.ndarray, dt: float,
               limits: Limits) -> None:
    """Refuse one command that would leave the box or move from the previous one faster than allowed.

    `dt` is the planned time between the two targets (never the jitter of the command loop)."""
    check_workspace(p, limits, "command")
    if dt > 0:
        check_speeds(np.array([0.0, dt]), np.array([[*p_prev, *q_prev], [*p, *q]]), limits, "the command would")


def check_force(force: np.ndarray | float, allowed: float, what: str) -> None:
    """Stop when the measured contact force (3,), or its norm, exceeds what the running skill allows."""
    f = float(np.linalg.norm(force))
    if f > allowed:
        raise ForceLimitError(f"contact force {f:.1f} N during {what} exceeds the limit of {allowed:.1f} N")
