"""Turn learned skills into streams of impedance targets for `robot/cmd`, limits applied; pure.

A `SkillPlan` is one skill's targets at `RATE_HZ` (time from the skill's start, pose, feed-forward wrench,
gripper command, the contact force allowed). `plan_skill` samples a learned skill's GMR reference, slows it
down where it would exceed the speed limits and limits its push; each such change from what was taught is a
warning in words on the plan (`SkillPlan.warnings`, shown on `executor/status`). `plan_demo` does the same
from a demonstration's own samples (the replay of thesis section 4.1); `transition` joins the robot's pose to
a skill's start (lift, travel, lower when far); `plan_handover` is a User Interaction's soft hold where it
began, `rejoin` the transition from wherever the person then left the robot. `plan_graph` chains them,
keeps the contact force continuous across them, makes the targets lead the tool by its impedance lag, and
checks the whole stream before anything moves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from services.executor.learning import GRIPPER_COMMAND, Demo, LearnedSkill, align_quats, min_jerk, skill_kind
from services.executor.safety import Limits, check_speeds, check_workspace, speed_ratio
from shared import skills as sk
from shared.skills import skill_ref

RATE_HZ = 100.0
#: plans are slowed to this share of the speed limits (margin for the interpolation of the command loop)
SPEED_SHARE = 0.9
#: peak speed of the executor's own transitions between skills (m/s), before the limits
TRANSIT_SPEED = 0.15
#: a skill that starts further than this from where the robot is gets a lift-travel-lower transition (m)
FAR = 0.03
#: height of a far transition's travel above the higher of its two ends (m)
TRANSIT_LIFT = 0.05
#: a gap smaller than this between skills needs no transition (m)
NEAR = 5e-4
#: the tool follows its impedance target as a critically damped spring of this natural frequency (rad/s): the
#: simulated cell's 800 N/m against the 1.0-1.6 kg it guides (22-28 rad/s); the tool trails a moving target
#: by 2 / TRACK_OMEGA (~80 ms, 8 mm at 0.1 m/s) unless the targets lead it (`lead_targets`)
TRACK_OMEGA = 25.0
#: the targets lead the tool fully where a plan pushes less than LEAD_FREE_N, not at all above LEAD_CONTACT_N (N)
LEAD_FREE_N = 1.0
LEAD_CONTACT_N = 3.0
#: a contact skill whose first or last push is above this (N) eases it in or out over EASE_S (s): a
#: person's push rises and falls in 0.1-0.35 s, it never steps. Below the contact threshold (5 N) the rest
#: of a push ends as in the demonstration, within the neighbouring skill's first samples (easing such small
#: rests held the tool still for 0.2 s at every Press's end, which read as a surplus Slide)
EASE_N = 5.0
EASE_S = 0.2
#: a Press pushes along one line while its contact force is above this (N): `along_push`
PUSH_N = 5.0
#: the feed-forward push is at most this share of the skill's contact-force stop (the measured force overshoots
#: the commanded push when the tool meets the surface)
PUSH_SHARE = 0.8
#: the robot/cmd `stiffness` (N/m x3, Nm/rad x3) of a hand-over's soft hold: 3 N moves the tool 1 cm (beyond
#: that the hold follows the person's hand: execution.HANDOVER_DRAG_M), 0.8 Nm turns it 0.1 rad; under half the
#: cell's 800 N/m, 20 Nm/rad, inside the robot side's 0..3000, 0..300 (docs/robot-side-limits.md)
HANDOVER_STIFFNESS = (300.0, 300.0, 300.0, 8.0, 8.0, 8.0)


@dataclass
class SkillPlan:
    """The targets of one skill (or of a transition to one) in the order they are sent."""

    skill_index: int  # index in the task graph of the skill this belongs to
    label: str
    kind: str  # gripper / contact / motion / transition / handover (holds its one pose until the person is done)
    t: np.ndarray  # (m,) s from the plan's start, increasing, t[0] = 0
    pose: np.ndarray  # (m, 7)
    wrench: np.ndarray | None  # (m, 6) feed-forward the robot applies at the TCP, base frame
    gripper: str | None  # "open" / "close": commanded when the plan starts
    allowed_force: float  # N: the measured contact force that stops the robot
    slowed: float = 1.0  # how much the plan was slowed to respect the speed limits
    warnings: tuple[str, ...] = ()  # what this plan does differently from what was taught, in words
    stiffness: np.ndarray | None = None  # (6,) robot/cmd stiffness while it runs; None: the robot's own
    wait_s: float | None = None  # a hand-over's own timeout (its `timeout` parameter); None: the executor's

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, tau: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Interpolated pose (7,) and wrench (6,) or None at plan time tau (held beyond the ends)."""
        tau = float(np.clip(tau, 0.0, self.t[-1]))
        j = int(np.clip(np.searchsorted(self.t, tau, side="right"), 1, len(self.t) - 1)) if len(self.t) > 1 else 0
        if len(self.t) == 1:
            return self.pose[0].copy(), None if self.wrench is None else self.wrench[0].copy()
        u = (tau - self.t[j - 1]) / (self.t[j] - self.t[j - 1])
        pose = self.pose[j - 1] + u * (self.pose[j] - self.pose[j - 1])
        pose[3:] /= np.linalg.norm(pose[3:])
        wrench = None if self.wrench is None else self.wrench[j - 1] + u * (self.wrench[j] - self.wrench[j - 1])
        return pose, wrench


def _slow_factor(t: np.ndarray, pose: np.ndarray, limits: Limits) -> tuple[float, str]:
    """How much slower than `t` the poses must be sent to keep SPEED_SHARE of the speed limits, and why."""
    dt = np.diff(t)
    if len(dt) == 0:
        return 1.0, ""
    v = float((np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) / dt).max())
    dot = np.clip(np.abs(np.sum(pose[:-1, 3:] * pose[1:, 3:], axis=1)), 0.0, 1.0)
    w = float((2 * np.arccos(dot) / dt).max())
    by_speed, by_turn = v / (SPEED_SHARE * limits.speed), w / (SPEED_SHARE * limits.max_angular_speed)
    if max(by_speed, by_turn) <= 1.0:
        return 1.0, ""
    if by_speed >= by_turn:
        mode = "reduced" if limits.reduced else "normal"
        return by_speed, (f"the taught {v:.2f} m/s is above {SPEED_SHARE:.0%} of the {mode}-mode speed limit "
                          f"{limits.speed:g} m/s")
    return by_turn, (f"the taught {w:.2f} rad/s turn is above {SPEED_SHARE:.0%} of the rotation limit "
                     f"{limits.max_angular_speed:g} rad/s")


def plan_reference(skill_index: int, label: str, kind: str, t: np.ndarray, pose: np.ndarray,
                   force: np.ndarray | None, limits: Limits, force_peak: float = 0.0) -> SkillPlan:
    """A plan from a reference sampled at times t (s from its start): resampled to RATE_HZ, slowed to
    the speed limits, and for contact skills the feed-forward wrench that reproduces the contact force."""
    t = np.asarray(t, float) - float(t[0])
    pose = np.asarray(pose, float).copy()
    pose[:, 3:] = align_quats(pose[:, 3:])
    slowed, why = _slow_factor(t, pose, limits)
    what = skill_ref(skill_index, label)
    warnings = [f"{what}: runs {slowed:.2f}x slower than taught ({why})"] if slowed > 1.0 + 1e-3 else []
    t = t * slowed
    n = max(2, int(np.ceil(t[-1] * RATE_HZ)) + 1)
    tt = np.linspace(0.0, max(t[-1], 1.0 / RATE_HZ), n)
    p = np.stack([np.interp(tt, t, pose[:, i]) for i in range(7)], 1)
    p[:, 3:] /= np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    wrench = None
    allowed = limits.allowed_force(kind == "contact", force_peak)
    if kind == "contact" and force is not None:
        f = np.stack([np.interp(tt, t, force[:, i]) for i in range(3)], 1)
        if label == sk.PRESS:
            p[:, :3] = along_push(p[:, :3], f, ease=int(round(EASE_S * RATE_HZ)))
        # the environment pushed the tool with f: the robot pushes with -f, never more than allowed
        norm = np.linalg.norm(f, axis=1, keepdims=True)
        cap = PUSH_SHARE * allowed
        if norm.max() > cap:
            stop = ("contact-force limit" if allowed >= limits.max_contact_force else
                    "contact force at which this skill stops")
            warnings.append(f"{what}: the taught {norm.max():.0f} N push is limited to {cap:.0f} N "
                            f"({PUSH_SHARE:.0%} of the {allowed:.0f} N {stop})")
        f = np.where(norm > cap, f * (cap / np.maximum(norm, 1e-9)), f)
        wrench = np.concatenate([-f, np.zeros_like(f)], 1)
    gripper = GRIPPER_COMMAND[label] if kind == "gripper" else None
    return SkillPlan(skill_index, label, kind, tt, p, wrench, gripper, allowed, slowed, tuple(warnings))


def along_push(p: np.ndarray, f: np.ndarray, threshold: float = PUSH_N, ease: int = 0) -> np.ndarray:
    """A Press's positions (m, 3) with what moved across its push removed where it pushes (contact force f,
    (m, 3)): a Press pushes along one line; the tool's drift across it in the demonstration was the
    compliance of the part and the hand, which the same push reproduces by itself (following the recorded
    drift too made the executed Press drift further, 8.5 instead of 6 mm, and read as a Slide). The line
    goes through where the tool was while it pushed (the positions' mean weighted by the push), which is
    where a loose part, seated by the push's first moments, holds it: a line through where the push began
    held the target up to 6 mm beside the seated part, and the spring's 4-5 N across the push made the tool
    creep back over the part for the whole hold, a Slide to the segmenter. The correction is weighted by the
    push (full above `threshold`), so it comes and goes as smoothly as the force does, and faded in and out
    over the first and last `ease` samples, so the plan still starts and ends where the demonstration did
    when its span begins or ends while pushing."""
    norm = np.linalg.norm(f, axis=1)
    pushing = np.flatnonzero(norm > threshold)
    if len(pushing) < 2:
        return p
    n = -f[pushing].sum(0)
    n /= np.linalg.norm(n)
    origin = (norm[pushing, None] * p[pushing]).sum(0) / norm[pushing].sum()
    line = origin + ((p - origin) @ n)[:, None] * n
    w = np.clip(norm / threshold, 0.0, 1.0)
    if ease > 0:
        k = np.arange(len(p))
        w = w * min_jerk(k / ease) * min_jerk((len(p) - 1 - k) / ease)
    return p + w[:, None] * (line - p)


def plan_handover(skill_index: int, label: str, pose: np.ndarray, limits: Limits,
                  force_peak: float = 0.0) -> SkillPlan:
    """A hand-over (User Interaction): the robot holds softly (`HANDOVER_STIFFNESS`, no feed-forward) at `pose`,
    where the skill began, until the person says done; the person's push on the tool is allowed as a contact
    skill's is (`Limits.allowed_force` of its demonstrated peak). Its two targets are one pose: the
    execution holds it as long as the person needs, not for a duration."""
    pose = np.asarray(pose, float).copy()
    pose[3:] /= np.linalg.norm(pose[3:])
    return SkillPlan(skill_index, label, "handover", np.array([0.0, 1.0 / RATE_HZ]), np.tile(pose, (2, 1)), None,
                     None, limits.allowed_force(True, force_peak), stiffness=np.array(HANDOVER_STIFFNESS))


def plan_skill(skill_index: int, skill: LearnedSkill, limits: Limits) -> SkillPlan:
    """The targets of a learned skill: its GMR reference over its mean duration (a hand-over: its start)."""
    if skill.kind == "handover":
        start, _ = skill.reference(np.zeros(1))
        return plan_handover(skill_index, skill.label, start[0], limits, skill.force_peak)
    n = max(2, int(np.ceil(skill.duration * RATE_HZ)) + 1)
    s = np.linspace(0.0, 1.0, n)
    pose, force = skill.reference(s)
    return plan_reference(skill_index, skill.label, skill.kind, s * skill.duration, pose,
                          force if skill.has_force else None, limits, skill.force_peak)


def plan_demo(skill_index: int, label: str, demo: Demo, limits: Limits) -> SkillPlan:
    """The targets that replay one demonstration of a skill as it was shown."""
    kind = skill_kind(label)
    peak = float(np.linalg.norm(demo.force, axis=1).max())
    if kind == "handover":
        return plan_handover(skill_index, label, demo.pose[0], limits, peak)
    return plan_reference(skill_index, label, kind, demo.t, demo.pose, demo.force if kind == "contact" else None,
                          limits, peak)


def _straight(p0: np.ndarray, p1: np.ndarray, speed: float, angular: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk segment between two poses: times and poses at RATE_HZ (peak speed = 1.875 mean)."""
    dist = float(np.linalg.norm(p1[:3] - p0[:3]))
    q1 = p1[3:] if np.dot(p0[3:], p1[3:]) >= 0 else -p1[3:]
    ang = 2 * float(np.arccos(np.clip(abs(np.dot(p0[3:], q1)), 0.0, 1.0)))
    duration = max(0.1, 1.875 * dist / speed, 1.875 * ang / angular)
    t = np.linspace(0.0, duration, max(2, int(np.ceil(duration * RATE_HZ)) + 1))
    s = min_jerk(t / duration)[:, None]
    pos = p0[:3] + s * (p1[:3] - p0[:3])
    quat = p0[3:] + s * (q1 - p0[3:])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return t, np.concatenate([pos, quat], 1)


def transition(skill_index: int, label: str, start: np.ndarray, goal: np.ndarray, limits: Limits,
               wrenches: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
               allowed: float | None = None) -> SkillPlan | None:
    """Targets from pose `start` to pose `goal` (a skill's first target), or None when they are close;
    far apart, the tool is lifted, carried above the goal and lowered onto it.

    `wrenches`: the feed-forward where the previous plan ended and where the next one starts, given when
    the contact goes on from one skill into the next: the push blends from the one to the other (it does
    not stop for the transition) under the contact allowance `allowed`."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    dist = float(np.linalg.norm(goal[:3] - start[:3]))
    if dist < NEAR and abs(float(np.dot(start[3:], goal[3:]))) > 1 - 1e-6:
        return None
    speed = min(TRANSIT_SPEED, SPEED_SHARE * limits.speed)
    angular = SPEED_SHARE * limits.max_angular_speed / 2
    if dist < FAR:
        waypoints = [start, goal]
    else:
        z = min(max(start[2], goal[2]) + TRANSIT_LIFT, limits.workspace_hi[2] - 0.01)
        waypoints = [start, np.r_[start[:2], max(z, start[2]), start[3:]],
                     np.r_[goal[:2], max(z, goal[2]), goal[3:]], goal]
    ts, ps = [np.zeros(1)], [start[None]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        if np.linalg.norm(b[:3] - a[:3]) < 1e-9 and abs(float(np.dot(a[3:], b[3:]))) > 1 - 1e-9:
            continue
        t, p = _straight(a, b, speed, angular)
        ts.append(ts[-1][-1] + t[1:])
        ps.append(p[1:])
    t, p = np.concatenate(ts), np.concatenate(ps)
    w0, w1 = wrenches
    if w0 is None and w1 is None:
        return SkillPlan(skill_index, label, "transition", t, p, None, None, limits.free_force)
    w0 = np.zeros(6) if w0 is None else np.asarray(w0, float)
    w1 = np.zeros(6) if w1 is None else np.asarray(w1, float)
    wrench = w0 + min_jerk(t / t[-1])[:, None] * (w1 - w0)
    return SkillPlan(skill_index, label, "transition", t, p, wrench, None,
                     max(limits.free_force, allowed or 0.0))


def lead_targets(plan: SkillPlan, omega: float = TRACK_OMEGA) -> SkillPlan:
    """The plan with its positions ahead of the reference by what the impedance makes the tool trail:
    target = x + 2 x' / w + x'' / w^2 inverts the critically damped spring x'' + 2 w x' + w^2 x = w^2 target,
    so the tool moves along the reference, on time (it reaches a surface at the demonstrated speed, not
    late and faster); each target is also held for a control period, half a period more lead. Where the plan
    pushes (above `LEAD_FREE_N`, fading out by `LEAD_CONTACT_N`) the surface, not the spring, stops the tool:
    no lead there (leading a set-down's stop pulled the target back and pressed 25 % too lightly)."""
    if len(plan.t) < 3:
        return plan
    p = plan.pose[:, :3]
    v = np.gradient(p, plan.t, axis=0)
    a = np.gradient(v, plan.t, axis=0)
    lead = (2.0 / omega + 0.5 / RATE_HZ) * v + a / omega ** 2
    if plan.wrench is not None:
        push = np.linalg.norm(plan.wrench[:, :3], axis=1)
        lead *= np.clip((LEAD_CONTACT_N - push) / (LEAD_CONTACT_N - LEAD_FREE_N), 0.0, 1.0)[:, None]
    pose = plan.pose.copy()
    pose[:, :3] = p + lead
    return replace(plan, pose=pose)


def _led_within_limits(plan: SkillPlan, limits: Limits) -> SkillPlan:
    """`lead_targets(plan)`, slowed further where the lead alone would take the targets past SPEED_SHARE of
    the speed limits: the lead's acceleration term makes a sharp start faster than the reference, and the
    executor slows what was taught rather than refuse it for its own compensation. Slowing by k divides the
    lead's speed term by k and its acceleration term by k squared, so a few rounds settle."""
    led = lead_targets(plan)
    for _ in range(8):
        excess = speed_ratio(led.t, led.pose, limits) / SPEED_SHARE
        if excess <= 1.0:
            break
        k = 1.02 * excess
        warnings = plan.warnings
        if plan.kind != "transition":
            warnings = (*warnings, f"{skill_ref(plan.skill_index, plan.label)}: runs {k:.2f}x slower so that its "
                                   f"targets, led by the robot's impedance lag, stay within {SPEED_SHARE:.0%} of "
                                   "the speed limits")
        plan = replace(plan, t=plan.t * k, slowed=plan.slowed * k, warnings=warnings)
        led = lead_targets(plan)
    return led


def _eased(plan: SkillPlan, at_start: bool) -> SkillPlan:
    """The plan with its push eased in from nothing before its first target (`at_start`) or out to nothing
    after its last one, the pose held there for `EASE_S`: the force of a contact skill never steps."""
    n = max(2, int(round(EASE_S * RATE_HZ)) + 1)
    t = np.linspace(0.0, EASE_S, n)
    grow = min_jerk(t / EASE_S)[:, None]
    if at_start:
        pose = np.tile(plan.pose[0], (n, 1))
        t_all = np.concatenate([t, EASE_S + plan.t[1:]])
        return replace(plan, t=t_all, pose=np.concatenate([pose, plan.pose[1:]]),
                       wrench=np.concatenate([grow * plan.wrench[0], plan.wrench[1:]]))
    pose = np.tile(plan.pose[-1], (n - 1, 1))
    return replace(plan, t=np.concatenate([plan.t, plan.t[-1] + t[1:]]), pose=np.concatenate([plan.pose, pose]),
                   wrench=np.concatenate([plan.wrench, (1.0 - grow[1:]) * plan.wrench[-1]]))


def _contact_goes_on(a: SkillPlan | None, b: SkillPlan | None) -> bool:
    """Plan b carries on the contact of plan a (both push, b starts near where a ended)."""
    return (a is not None and b is not None and a.wrench is not None and b.wrench is not None
            and float(np.linalg.norm(b.pose[0, :3] - a.pose[-1, :3])) < FAR)


def _pushes(wrench: np.ndarray) -> bool:
    return float(np.linalg.norm(wrench[:3])) > EASE_N


def plan_graph(skills: list[tuple[int, str, SkillPlan | Callable[[np.ndarray], SkillPlan]]], start_pose: np.ndarray,
               limits: Limits) -> list[SkillPlan]:
    """Chain skill plans `(graph index, label, plan)` from the robot's pose, with transitions between them,
    and check the whole stream (workspace, speeds): a plan that would leave the limits is refused here,
    before the robot moves, with a `SafetyError` naming the skill.

    The contact force is continuous: a contact that goes on from one skill into the next is pushed through
    their transition; a contact skill that starts or ends pushing (its span cut while the person still
    pushed) eases its push in or out at its first or last pose (`_eased`), as a person's hand does. Every
    plan's targets lead the tool by its impedance lag (`lead_targets`). A plan may be given as a function of
    the pose the robot will have reached when it starts (a skill run from its parameters)."""
    plans: list[SkillPlan] = []
    here = np.asarray(start_pose, float)
    for _, _, p in skills:  # a skill run from its parameters is planned from where the robot will be then
        plans.append(p if isinstance(p, SkillPlan) else p(here))
        here = plans[-1].pose[-1]
    for k, plan in enumerate(plans):
        if plan.wrench is None:
            continue
        if _pushes(plan.wrench[0]) and not _contact_goes_on(plans[k - 1] if k else None, plan):
            plan = _eased(plan, at_start=True)
        if _pushes(plan.wrench[-1]) and not _contact_goes_on(plan, plans[k + 1] if k + 1 < len(plans) else None):
            plan = _eased(plan, at_start=False)
        plans[k] = plan
    out: list[SkillPlan] = []
    here = np.asarray(start_pose, float)
    prev: SkillPlan | None = None
    for (index, label, _), plan in zip(skills, plans, strict=True):
        sk.check_label(label)
        if _contact_goes_on(prev, plan):
            move = transition(index, label, here, plan.pose[0], limits, (prev.wrench[-1], plan.wrench[0]),
                              max(plan.allowed_force, prev.allowed_force))
        else:
            move = transition(index, label, here, plan.pose[0], limits)
        for p in ([move] if move is not None else []) + [plan]:
            out.append(_checked(p, limits))
        here = plan.pose[-1]
        prev = plan
    return out


def _checked(plan: SkillPlan, limits: Limits) -> SkillPlan:
    """The plan's targets led (`_led_within_limits`), refused (`SafetyError` naming the skill) where they would
    leave the workspace or the speed limits."""
    p = _led_within_limits(plan, limits)
    what = skill_ref(p.skill_index, p.label, "transition" if p.kind == "transition" else "")
    check_workspace(p.pose[:, :3], limits, f"{what}: target")
    check_speeds(p.t, p.pose, limits, f"{what}: the targets would")
    return p


def rejoin(skill_index: int, label: str, here: np.ndarray, goal: np.ndarray, limits: Limits) -> SkillPlan | None:
    """The transition from `here`, where a hand-over left the robot (the person may have moved it), to `goal`,
    the next skill's first target: planned when the person is done, led and checked as `plan_graph`'s
    (`SafetyError` when it would leave the limits); None when the robot is already there."""
    move = transition(skill_index, label, here, goal, limits)
    return None if move is None else _checked(move, limits)
