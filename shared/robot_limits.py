"""The robot side's own limits on `robot/cmd` and the checks that apply them; pure (docs/robot-side-limits.md).

Whoever sends a command (the executor, a script on the development router, a replay of old traffic), the
robot follows it only within these limits, as a real arm's controller does: `check_command` refuses a
command that is stale or stamped ahead of the robot's clock, outside the workspace, pushes or stiffens more
than allowed, or moves the target further than `max_jump` from every pose it may legitimately start from;
the robot's internal target then moves to an accepted one over `ramp_duration`, no faster than the speed
limits (Franka's Cartesian rate limiter does the same). A refused command changes nothing: the robot keeps
following its last accepted target. `ThrottledLog` reports refusals and clamps without flooding the log.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from shared.robot import CommandRefused, RobotCommand


@dataclass(frozen=True)
class CommandLimits:
    """What the robot accepts from `robot/cmd`; each field: meaning, unit, and where its value comes from."""

    # m/s, the tool-centre target's speed: Franka's Cartesian limit, the executor's normal-mode limit
    max_speed: float = 1.7
    # rad/s, the target's rotation speed: the executor's limit (Franka's is 2.5; the robot never refuses
    # what the executor legitimately sends)
    max_angular_speed: float = 3.0
    # m and rad: a target further than this from the previous target, from where the tool is and from where
    # it was at the command's `t` is refused (the executor moves its target <= 1 cm per command)
    max_jump: float = 0.05
    max_jump_angle: float = 0.3
    # N and Nm, feed-forward at the TCP: the executor's never-more contact force (it sends <= 0.8 of it);
    # the torque is that force at the sensor-to-TCP lever (0.14 m)
    max_force: float = 60.0
    max_torque: float = 8.4
    # N/m and Nm/rad, the top of Franka's Cartesian impedance range (the executor sends none: 800 / 20)
    max_stiffness: tuple[float, float] = (3000.0, 300.0)
    # s of robot time between the command's `t` and its arrival, at real-time speed (`scaled_for`): the
    # executor's round trip measured up to 0.85 s (p99 0.34 s) on a loaded 2-core machine; a false refusal
    # holds the robot, and a run of them leaves it behind the executor's next targets (a jump)
    max_age_s: float = 2.0
    # s a command's `t` may be ahead of the robot's clock (its rounding): more comes from another clock
    max_lead_s: float = 0.001
    workspace_lo: tuple[float, float, float] = (0.0, -0.45, -0.02)  # m, tool-centre targets accepted (box)
    workspace_hi: tuple[float, float, float] = (0.85, 0.45, 0.60)

    def scaled_for(self, speed: float) -> CommandLimits:
        """The limits of a simulation running `speed` x real time: a command's latency is wall time (the
        network, the sender's scheduling), so it takes `speed` times as much of the faster robot's clock."""
        return replace(self, max_age_s=self.max_age_s * max(1.0, speed))


DEFAULT_LIMITS = CommandLimits()


def quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """The rotation angle (rad) between two unit quaternions, either sign."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """The unit quaternion a share u in [0, 1] of the way from q0 to q1 (the short way)."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + u * (q1 - q0)
    else:
        theta = math.acos(dot)
        q = (math.sin((1.0 - u) * theta) * q0 + math.sin(u * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


class PoseHistory:
    """Where the tool was over the last `span_s` of robot time (one entry per physics chunk)."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self._entries: deque[tuple[float, np.ndarray]] = deque()

    def add(self, t: float, pose: np.ndarray) -> None:
        self._entries.append((t, pose))
        while self._entries and self._entries[0][0] < t - self.span_s:
            self._entries.popleft()

    def around(self, t: float) -> list[np.ndarray]:
        """The poses recorded just before and just after robot time t (none if t is not covered)."""
        out: list[np.ndarray] = []
        for ti, pose in reversed(self._entries):  # commands are fresh: the newest entries are the ones asked for
            out.append(pose)
            if ti <= t:
                break
        return out[-2:] if out and self._entries and self._entries[0][0] <= t else []


def _near(p: np.ndarray, q: np.ndarray, anchor: np.ndarray, limits: CommandLimits) -> bool:
    return (float(np.linalg.norm(p - anchor[:3])) <= limits.max_jump
            and quat_angle(q, anchor[3:]) <= limits.max_jump_angle)


def check_command(cmd: RobotCommand, now: float, target: np.ndarray, pose: np.ndarray, history: PoseHistory,
                  limits: CommandLimits = DEFAULT_LIMITS) -> None:
    """Refuse (`CommandRefused`) a command the robot must not follow; return if it may.

    `now`: the robot's clock; `target`: the previous accepted target (7,); `pose`: the tool's pose now (7,);
    `history`: where the tool was lately (the executor's hold after a force stop targets the pose it saw)."""
    if cmd.t is not None:
        age = now - cmd.t
        if age > limits.max_age_s:
            raise CommandRefused("stale", f"robot/cmd refused: its t={cmd.t:.3f} s is {age:.3f} s older than the "
                                 f"robot's clock ({now:.3f} s), the limit is {limits.max_age_s:g} s; stamp each "
                                 "command with the robot time of the newest robot/ft you have")
        if -age > limits.max_lead_s:
            raise CommandRefused("ahead", f"robot/cmd refused: its t={cmd.t:.3f} s is ahead of the robot's clock "
                                 f"({now:.3f} s): it was not computed from this robot's samples")
    lo, hi = np.array(limits.workspace_lo), np.array(limits.workspace_hi)
    if np.any(cmd.p < lo) or np.any(cmd.p > hi):
        raise CommandRefused("workspace", f"robot/cmd refused: p={cmd.p.round(4).tolist()} is outside the "
                             f"workspace {lo.tolist()}..{hi.tolist()} m")
    if cmd.wrench is not None:
        f, tau = float(np.linalg.norm(cmd.wrench[:3])), float(np.linalg.norm(cmd.wrench[3:]))
        if f > limits.max_force or tau > limits.max_torque:
            raise CommandRefused("force", f"robot/cmd refused: a feed-forward of {f:.1f} N / {tau:.2f} Nm; the "
                                 f"limits are {limits.max_force:g} N and {limits.max_torque:g} Nm")
    if cmd.stiffness is not None:
        kt, kr = limits.max_stiffness
        k = cmd.stiffness
        if np.any(k < 0) or np.any(k[:3] > kt) or np.any(k[3:] > kr):
            raise CommandRefused("stiffness", f"robot/cmd refused: stiffness {np.round(k, 1).tolist()} must lie in "
                                 f"[0, {kt:g}] N/m and [0, {kr:g}] Nm/rad")
    anchors = [target, pose, *(history.around(cmd.t) if cmd.t is not None else [])]
    if not any(_near(cmd.p, cmd.q, a, limits) for a in anchors):
        near = min(anchors, key=lambda a: float(np.linalg.norm(cmd.p - a[:3])))
        raise CommandRefused("jump", f"robot/cmd refused: the target is {np.linalg.norm(cmd.p - near[:3]):.3f} m and "
                             f"{quat_angle(cmd.q, near[3:]):.2f} rad from the previous target and from the tool; the "
                             f"limits are {limits.max_jump:g} m and {limits.max_jump_angle:g} rad: move it in steps")


def ramp_duration(p0: np.ndarray, q0: np.ndarray, p1: np.ndarray, q1: np.ndarray, period: float,
                  limits: CommandLimits = DEFAULT_LIMITS) -> tuple[float, bool]:
    """How long the internal target takes on its straight way from (p0, q0) to (p1, q1): the control period,
    or longer where the speed limits need it; and whether they did (a clamped command)."""
    need = max(float(np.linalg.norm(p1 - p0)) / limits.max_speed, quat_angle(q0, q1) / limits.max_angular_speed)
    return max(period, need), need > period


class ThrottledLog:
    """One warning per kind at most every `every_s` s, saying how many of that kind it left out."""

    def __init__(self, logger: logging.Logger, every_s: float = 1.0) -> None:
        self.logger = logger
        self.every_s = every_s
        self._last: dict[str, tuple[float, int]] = {}  # kind -> (monotonic time of the last report, left out)

    def warning(self, kind: str, message: str) -> None:
        now = time.monotonic()
        at, hidden = self._last.get(kind, (-math.inf, 0))
        if now - at < self.every_s:
            self._last[kind] = (at, hidden + 1)
            return
        more = f" ({hidden} more {kind} since the last report)" if hidden else ""
        self.logger.warning("%s%s", message, more)
        self._last[kind] = (now, 0)
