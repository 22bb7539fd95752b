"""Skills from their parameters (issue 21; `shared.skills.PARAMETERS`): pure.

A skill inserted by hand has no samples: it runs from its parameters alone, starting where the robot is when
it comes (so its plan is made then: `ParametricSkill.plan(here)`). A taught skill whose parameters were set by
hand runs as learned with those parameters in place of what was learned (`with_parameters`): the path bent
to end at `target`, the push scaled to `force` and turned to `direction`, the whole stretched to `duration`.
The limits of `plan_graph` (workspace, speeds, forces) apply to both as to any plan.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.executor.learning import LearningError, min_jerk, skill_kind
from services.executor.plan import RATE_HZ, SkillPlan, plan_handover, plan_reference
from services.executor.safety import Limits
from shared import skills as sk
from shared.skills import skill_ref

#: an inserted motion without `duration` takes its distance at this speed (m/s), and at least MIN_MOVE_S
INSERTED_SPEED = 0.1
MIN_MOVE_S = 1.0
#: an inserted Press without `force` / `duration` / `direction`
PRESS_FORCE_N = 10.0
PRESS_S = 2.0
DOWN = (0.0, 0.0, -1.0)
#: an inserted Peg-in-hole goes `depth` down (default PEG_DEPTH_M) pushing PEG_FORCE_N
PEG_DEPTH_M = 0.02
PEG_FORCE_N = 5.0
#: an inserted push rises and falls over this long (s), as a person's does
RAMP_S = 0.3
#: a wait (a Move without target) without `duration`
WAIT_S = 1.0


@dataclass(frozen=True)
class ParametricSkill:
    """A skill run from its parameters; its plan is made from the robot's pose when it comes."""

    index: int
    label: str
    params: Mapping[str, Any]

    def plan(self, here: np.ndarray, limits: Limits) -> SkillPlan:
        p, label = self.params, self.label
        start = np.asarray(here, float)
        kind = skill_kind(label)
        if label in (sk.SLIDE, sk.CONTOUR):
            raise LearningError(f"{skill_ref(self.index, label)} was inserted without a demonstration: a "
                                f"{sk.DISPLAY_NAMES[label]} needs the path a person showed; teach it, or insert a "
                                "Press or Move with parameters")
        if label == sk.PRESS:
            target = np.asarray(p.get("target", start[:3]), float)
            return _push(self.index, label, start, target, float(p.get("force", PRESS_FORCE_N)),
                         np.asarray(p.get("direction", DOWN), float), 0.0, float(p.get("duration", PRESS_S)),
                         limits)
        if label == sk.PEG_IN_HOLE:
            depth = float(p.get("depth", PEG_DEPTH_M))
            return _push(self.index, label, start, start[:3], PEG_FORCE_N, np.asarray(DOWN), depth,
                         float(p.get("duration", max(MIN_MOVE_S, depth / INSERTED_SPEED * 4))), limits)
        if label == sk.USER:  # the robot hands over where it is
            return replace(plan_handover(self.index, label, start, limits), wait_s=p.get("timeout"))
        # a motion (Move, and the gripper skills: the command at the end)
        target = np.asarray(p.get("target", start[:3]), float)
        distance = float(np.linalg.norm(target - start[:3]))
        default = WAIT_S if distance < 1e-6 else max(MIN_MOVE_S, distance / INSERTED_SPEED)
        duration = float(p.get("duration", default))
        t = np.arange(int(np.ceil(duration * RATE_HZ)) + 1) / RATE_HZ
        w = min_jerk(t / max(t[-1], 1e-9))[:, None]
        pose = np.tile(start, (len(t), 1))
        pose[:, :3] = start[:3] + w * (target - start[:3])
        return plan_reference(self.index, label, "gripper" if kind == "gripper" else "motion", t, pose, None, limits)


def _push(index: int, label: str, start: np.ndarray, at: np.ndarray, force: float, direction: np.ndarray,
          travel: float, duration: float, limits: Limits) -> SkillPlan:
    """Go to `at` (min jerk), then push `force` along `direction`, rising and falling over RAMP_S, moving
    `travel` m along it meanwhile; `duration` is the push's (the approach adds its own time)."""
    direction = direction / np.linalg.norm(direction)
    approach = float(np.linalg.norm(at - start[:3]))
    t_go = max(MIN_MOVE_S, approach / INSERTED_SPEED) if approach > 1e-6 else 0.0
    t = np.arange(int(np.ceil((t_go + duration) * RATE_HZ)) + 1) / RATE_HZ
    go = min_jerk(t / max(t_go, 1e-9))[:, None] if t_go else np.ones((len(t), 1))
    s = np.clip((t - t_go) / max(duration, 1e-9), 0.0, 1.0)
    pose = np.tile(start, (len(t), 1))
    pose[:, :3] = start[:3] + go * (at - start[:3]) + min_jerk(s)[:, None] * travel * direction
    rise = np.clip((t - t_go) / RAMP_S, 0.0, 1.0) * np.clip((t_go + duration - t) / RAMP_S, 0.0, 1.0)
    env = -(force * min_jerk(rise))[:, None] * direction  # what the surface pushes back: the robot pushes -env
    return plan_reference(index, label, "contact", t, pose, env, limits, force)


def with_parameters(plan: SkillPlan, params: Mapping[str, Any], last: bool = True,
                    time_scale: float | None = None) -> SkillPlan:
    """A learned skill's plan (or one of its parts) with the parameters set by hand in place of what was
    learned: `last` says this is the skill's last part, where a `target` bends the path to; `time_scale`
    stretches it (the skill's `duration` over its parts' learned durations)."""
    pose, wrench, t = plan.pose.copy(), None if plan.wrench is None else plan.wrench.copy(), plan.t.copy()
    if "target" in params and last:
        offset = np.asarray(params["target"], float) - pose[-1, :3]
        pose[:, :3] += min_jerk(t / max(t[-1], 1e-9))[:, None] * offset
    if wrench is not None:
        push = np.linalg.norm(wrench[:, :3], axis=1)
        pushing = push > 1.0
        if "direction" in params and pushing.any():
            d = np.asarray(params["direction"], float)
            wrench[:, :3] = push[:, None] * d / np.linalg.norm(d)
        if "force" in params and pushing.any():
            wrench[:, :3] *= float(params["force"]) / float(push[pushing].mean())
    if time_scale is not None and plan.kind != "handover":  # a hand-over lasts as long as the person needs
        t = t * time_scale
    wait_s = float(params["timeout"]) if "timeout" in params else plan.wait_s
    return replace(plan, t=t, pose=pose, wrench=wrench, wait_s=wait_s)
