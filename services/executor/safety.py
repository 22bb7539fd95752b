"""The executor's safety limits (ARCHITECTURE.md section 9) and the checks that refuse a motion; pure.

A planned stream of targets is checked as a whole before the robot moves (workspace box, tool speed from
one target to the next, feed-forward force); while running, every command is checked again and the
measured contact force is watched: above `free_force` outside planned contact skills, or above a contact
skill's own allowance, the executor stops. Each refusal is a `SafetyError` whose text says what and where.
`RobotPresence` judges whether the robot is there (its stream and its liveliness token; the watchdog).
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
    # s of this process's running time without a new robot/ft before the executor stops the run
    # (`RobotPresence`; a robot whose token goes is stopped at once). The plan follows the robot's clock, so
    # while no sample comes the target stands still: the robot holds at its last target, as the stop would
    # make it, and the limit only decides whether the run goes on when the samples come back. On a 2-core
    # machine at load 12-15 a simulator's stream paused for up to 0.5-0.8 s so counted, its own clock with it
    watchdog_s: float = 1.0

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


def _speeds(t: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool speed (m/s) and rotation speed (rad/s) between consecutive targets (times must increase)."""
    dt = np.diff(t)
    return (np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) / dt, _angles(pose[:-1, 3:], pose[1:, 3:]) / dt)


def speed_ratio(t: np.ndarray, pose: np.ndarray, limits: Limits) -> float:
    """The largest share of the speed limits (tool speed or rotation) a stream of targets uses."""
    t, pose = np.asarray(t, float), np.asarray(pose, float)
    if len(t) < 2:
        return 0.0
    v, w = _speeds(t, pose)
    return float(max(v.max() / limits.speed, w.max() / limits.max_angular_speed))


def check_speeds(t: np.ndarray, pose: np.ndarray, limits: Limits, what: str = "targets") -> None:
    """Refuse a stream of targets (times (n,), poses (n, 7)) that moves the tool faster than allowed."""
    t = np.asarray(t, float)
    pose = np.asarray(pose, float)
    if len(t) < 2:
        return
    if np.any(np.diff(t) <= 0):
        raise SafetyError(f"{what}: target times must increase")
    v, w = _speeds(t, pose)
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


@dataclass
class RobotPresence:
    """Whether the robot is there, judged by its own stream and its liveliness token, not by this process's
    scheduling (ARCHITECTURE.md section 9); pure: the caller passes its monotonic clock (s).

    A sample is a sign of life when its robot time `t` is later than the previous one's (a repeated or older
    sample is not). Silence is counted over the time this process runs its command loop: each `tick(now)`, once
    per control period after the queued inputs are handled, adds the time since the previous tick (or since
    the latest sample) but at most `tick_cap_s`. A stall of this process (descheduled, a GC pause, a burst of
    queued samples) so adds one capped step, not its length, and the ticks after it see the samples it
    delayed; a robot whose stream stops is silent on every tick. The robot is gone when its token is absent,
    or after `limit_s` of silence so counted.
    """

    limit_s: float
    tick_cap_s: float
    key: str  # the stream watched (robot/ft)
    token: str  # the robot's liveliness token (service/sim)
    token_alive: bool = False
    last_t: float | None = None  # robot time of the latest new sample
    last_wall: float | None = None  # this process's clock when it was handled
    silence_s: float = 0.0  # running time since then
    longest_silence_s: float = 0.0
    _tick_wall: float | None = None

    def sample(self, t: float, now: float) -> None:
        if self.last_t is None or t > self.last_t:
            self.last_t, self.last_wall, self.silence_s = t, now, 0.0

    def tick(self, now: float) -> None:
        if self._tick_wall is not None and self.last_wall is not None:
            self.silence_s += min(max(0.0, now - max(self._tick_wall, self.last_wall)), self.tick_cap_s)
            self.longest_silence_s = max(self.longest_silence_s, self.silence_s)
        self._tick_wall = now

    def problem(self, now: float) -> str | None:
        """None while the robot is there; else what was seen, in words."""
        token = f"the robot's liveliness token {self.token} is {'present' if self.token_alive else 'absent'}"
        if self.last_t is None:
            return f"no {self.key} from the robot yet ({token})"
        last = (f"the last {self.key} at robot time {self.last_t:.3f} s, received {now - self.last_wall:.2f} s "
                f"ago")
        if not self.token_alive:
            return f"{token} (its service stopped or lost its link; {last})"
        if self.silence_s > self.limit_s:
            return f"no new {self.key} for {self.silence_s:.2f} s of this executor's running time ({last}; {token})"
        return None
