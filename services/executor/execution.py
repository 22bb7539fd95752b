"""Running a chain of skill plans against the robot's streams: the one command loop of the executor; pure.

`RobotState` folds the contract messages `robot/ft|pose|gripper|tool` into the latest observation (pose,
contact force in the base frame with the tool's weight removed, gripper status, and the largest contact
force of every `robot/ft` sample since the previous observation: a spike between two updates is not
missed). `Execution.update(obs)` is called once per control period with that observation and returns the
`robot/cmd` payload to send; plan time follows the robot's clock, so a faster or slower simulation is
followed exactly, but advances at most `MAX_PLAN_STEP_S` per update: after a stall of the command loop (a
loaded machine, a burst of late messages) the plan goes on from where it stopped instead of skipping
ahead, so the impedance target never jumps (a jump of 6 cm after a 0.22 s stall shook the tool hard enough
to read 28 N); and no command moves the target more than `MAX_TARGET_STEP_M` from the previous one. It
checks every command and the measured force (`safety`), waits for the gripper to settle in gripper skills,
and queues `executor/status` events whenever the skill (or the state) changes. A stop holds the last
commanded target (the tool comes to rest where it was going); a stop for too much force holds the measured
pose. The live service and the offline `run_on_runner` both use it.

A hand-over (plan kind "handover", a User Interaction) is the robot's turn to wait: it holds softly where the
skill began (the plan's `stiffness`, no feed-forward) and says `waiting` with what the person is to do, until
`hand_back` (the teach pedal, CONTINUE on the page) or `handover_timeout_s` of robot time (then it stops,
saying so). Force checks go on meanwhile. The person may move the robot: the next skill is joined from where
it is when they are done (`plan.rejoin`), and a stop during the hand-over holds the robot where it is.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.executor.learning import contact_force
from services.executor.plan import RATE_HZ, SkillPlan, rejoin
from services.executor.safety import ForceLimitError, Limits, SafetyError, check_force, check_step
from shared import keys
from shared.skills import skill_number, skill_ref

log = logging.getLogger(__name__)

#: a gripper skill waits at most this long beyond its demonstrated duration for the fingers to settle (s)
GRIPPER_TIMEOUT_S = 3.0
#: the gripper status may take this long to show the fingers moving after a command (s)
GRIPPER_START_S = 0.3
#: plan time advances at most this much per update (s of robot time; normal: one control period of the
#: robot's clock, 10-20 ms): longer gaps between updates delay the plan instead of making the target jump
MAX_PLAN_STEP_S = 0.05
#: a command moves the target at most this far from the previous one (m): where updates come seldom (a loaded
#: machine, a simulation faster than the wall clock) the plan is slowed instead, since each step of the target
#: jolts the tool (1 cm: ~5 N of inertia on the sensor; 4 cm gave 21 N and the 20 N stop in a Move)
MAX_TARGET_STEP_M = 0.01
#: robot/ft readings kept between two observations for the force check (500 Hz: 1 s)
UNSEEN_FT = 500
#: how long a hand-over waits for the person to say done before the run stops (s of robot time)
HANDOVER_TIMEOUT_S = 60.0
#: a hand-over's soft hold follows the tool where the person drags it further than this from the held target (m,
#: rad): the spring pulls at most stiffness x this (300 N/m: 3 N), so a person pushing harder guides the robot
#: and, letting go, it springs back by at most this, staying about where they left it; a steady load below that
#: pull (a held object's weight) does not make it creep. With a fixed target the tool sprang back to where the
#: hold began, and restoring the robot's stiffness with the tool 6 cm from that target pulled it back: 24.6 N
HANDOVER_DRAG_M = 0.01
HANDOVER_DRAG_RAD = 0.1


@dataclass
class Observation:
    """The robot at one moment."""

    t: float
    pose: np.ndarray  # (7,)
    force: np.ndarray  # (3,) contact force on the tool, base frame
    status: int  # gripper -1/0/1
    width: float
    peak: float = 0.0  # N, the largest contact force norm of the robot/ft samples since the previous observation


class RobotState:
    """The latest robot observation, from the robot's own messages."""

    def __init__(self) -> None:
        self.t: float | None = None  # time of the latest robot/ft
        self.ft: np.ndarray | None = None
        #: raw robot/ft readings since the previous observation (bounded: an idle service observes nothing)
        self._unseen: deque[list[float]] = deque(maxlen=UNSEEN_FT)
        self.pose: np.ndarray | None = None
        self.status = -1
        self.width = 1.0
        self.tool: dict[str, Any] | None = None

    def offer(self, key: str, msg: Mapping[str, Any]) -> None:
        if key == keys.ROBOT_FT:
            self.t = float(msg["t"])
            self.ft = np.array([*msg["f"], *msg["tau"]], float)
            self._unseen.append([*msg["f"], *msg["tau"]])
        elif key == keys.ROBOT_POSE:
            self.pose = np.array([*msg["p"], *msg["q"]], float)
        elif key == keys.ROBOT_GRIPPER:
            self.status = int(msg["status"])
            self.width = float(msg["width"])
        elif key == keys.ROBOT_TOOL:
            self.tool = {"mass": float(msg["mass"]), "com": list(msg["com"])}

    @property
    def ready(self) -> bool:
        return self.t is not None and self.pose is not None and self.ft is not None

    def observation(self) -> Observation:
        if not self.ready:
            raise RuntimeError("no robot/ft and robot/pose received yet")
        q = self.pose[3:] / np.linalg.norm(self.pose[3:])
        raw = np.array(self._unseen, float) if self._unseen else self.ft[None]
        self._unseen.clear()
        f = contact_force(raw, np.tile(q, (len(raw), 1)), self.tool)
        return Observation(self.t, self.pose.copy(), f[-1], self.status, self.width,
                           float(np.linalg.norm(f, axis=1).max()))


@dataclass
class Span:
    """When one plan ran, on the robot's clock."""

    skill_index: int
    label: str
    kind: str
    t_start: float
    t_end: float


@dataclass
class Execution:
    """Sends the targets of `plans` in order; `state` running / done / error / stopped (`waiting`: running, in a
    hand-over)."""

    plans: list[SkillPlan]
    limits: Limits = field(default_factory=Limits)
    handover_timeout_s: float = HANDOVER_TIMEOUT_S
    state: str = "running"
    message: str = ""
    events: list[dict[str, Any]] = field(default_factory=list)  # executor/status payloads without t
    spans: list[Span] = field(default_factory=list)
    stalls: int = 0  # updates that came more than MAX_PLAN_STEP_S of robot time after the previous one
    _i: int = 0
    _t0: float | None = None  # robot time the current plan started at
    _tau: float = 0.0  # plan time of the current plan
    _obs_t: float | None = None  # robot time of the previous update
    _last: tuple[np.ndarray, float] | None = None  # last commanded pose and its plan clock
    _clock: float = 0.0  # plan time sent so far, over all plans
    _gripper: str | None = None
    _seen_moving: bool = False
    _reported: int = -2
    _handed_back: str | None = None  # who said the current hand-over is done
    _hold: np.ndarray | None = None  # the current hand-over's target, dragged by the person (`_dragged`)

    def __post_init__(self) -> None:
        if not self.plans:
            self.state = "done"

    @property
    def finished(self) -> bool:
        return self.state != "running"

    @property
    def current(self) -> SkillPlan | None:
        return self.plans[self._i] if self._i < len(self.plans) else None

    @property
    def waiting(self) -> bool:
        """In a hand-over, waiting for the person (it has begun and nobody has said done yet)."""
        plan = self.current
        return (not self.finished and plan is not None and plan.kind == "handover" and self._t0 is not None
                and self._handed_back is None)

    def hand_back(self, by: str) -> bool:
        """The person is done with the hand-over (`by`: the teach pedal, CONTINUE on the page): the run goes on
        at the next update, from where the robot is. False (nothing changes) when no hand-over waits."""
        if not self.waiting:
            return False
        self._handed_back = by
        log.info("%s: done, said by %s", skill_ref(self.current.skill_index, self.current.label), by)
        return True

    def _wait_s(self, plan: SkillPlan) -> float:
        """How long a hand-over waits for the person: its `timeout` parameter, else the executor's."""
        return plan.wait_s if plan.wait_s is not None else self.handover_timeout_s

    def update(self, obs: Observation) -> dict[str, Any] | None:
        """The command for this control period (None once finished; the last one ends the execution)."""
        if self.finished:
            return None
        gap = 0.0 if self._obs_t is None else max(0.0, obs.t - self._obs_t)
        self._obs_t = obs.t
        if gap > MAX_PLAN_STEP_S:
            self.stalls += 1
            log.warning("%.3f s of robot time since the previous command (a stalled command loop); the plan "
                        "goes on from where it was, %.3f s late", gap, gap - MAX_PLAN_STEP_S)
        try:
            return self._update(obs, min(gap, MAX_PLAN_STEP_S))
        except ForceLimitError as e:
            return self.fail(str(e), obs, at_target=False)
        except SafetyError as e:
            return self.fail(str(e), obs)

    def fail(self, message: str, obs: Observation | None, at_target: bool = True) -> dict[str, Any] | None:
        """Stop with an error and hold without force: at the last commanded target (`at_target`, a smooth
        stop), or where the robot is measured (after too much force: that eases the contact)."""
        return self._halt("error", message, obs, at_target)

    def stop(self, obs: Observation | None, message: str = "stopped on request") -> dict[str, Any] | None:
        """Stop on request: hold at the last commanded target, without force."""
        return self._halt("stopped", message, obs, True)

    def _halt(self, state: str, message: str, obs: Observation | None, at_target: bool) -> dict[str, Any] | None:
        if self.finished:
            return None
        self._close_span(obs.t if obs is not None else None)
        self.state, self.message = state, message
        plan = self.current
        if plan is not None and plan.kind == "handover" and self._t0 is not None:
            at_target = False  # the person may have moved the robot: it is not pulled back stiffly out of their hand
        self._event(state, plan, message)
        log.log(logging.WARNING if state == "error" else logging.INFO, "execution %s: %s", state, message)
        if obs is None:
            return None
        if at_target and self._last is not None:
            # the tool trails its target by the impedance's lag (~8 mm at 0.1 m/s): holding the last target
            # lets it come to rest where it was going; holding the measured pose, which is older than the
            # robot by the streams' latency, would pull it back
            pose = self._last[0]
            return {"t": obs.t, "p": pose[:3].tolist(), "q": (pose[3:] / np.linalg.norm(pose[3:])).tolist()}
        return hold_command(obs)

    def _event(self, state: str, plan: SkillPlan | None, message: str = "") -> None:
        ev: dict[str, Any] = {"state": state, "skill_index": plan.skill_index if plan else -1,
                              "label": plan.label if plan else ""}
        if message:
            ev["message"] = message
        self.events.append(ev)

    def _close_span(self, t: float | None) -> None:
        if self._t0 is not None and t is not None and self.current is not None:
            p = self.current
            self.spans.append(Span(p.skill_index, p.label, p.kind, self._t0, t))

    def _update(self, obs: Observation, step: float) -> dict[str, Any] | None:
        plan = self.current
        if self._t0 is None:
            self._t0 = obs.t
            self._tau = 0.0
            self._seen_moving = False
            if plan.gripper is not None:
                self._gripper = plan.gripper
            if plan.skill_index != self._reported:
                self._reported = plan.skill_index
                self._event("running", plan)
            if plan.kind == "handover":
                self._handed_back = None
                self._hold = plan.pose[0].copy()
                self._event("waiting", plan, handover_message(plan, self._wait_s(plan)))
        else:
            self._tau += step
        tau = self._tau
        check_force(max(obs.peak, float(np.linalg.norm(obs.force))), plan.allowed_force,
                    skill_ref(plan.skill_index, plan.label, "transition" if plan.kind == "transition" else ""))
        if plan.kind == "gripper" and obs.status == 0:
            self._seen_moving = True
        if plan.kind == "handover" and self._handed_back is None and obs.t - self._t0 > self._wait_s(plan):
            last = all(p.skill_index == plan.skill_index for p in self.plans[self._i:])
            return self._halt("stopped", handover_timeout_message(plan, self._wait_s(plan), last), obs,
                              at_target=False)
        if self._plan_over(plan, tau, obs):
            self._close_span(obs.t)
            self._i += 1
            self._t0 = None
            self._clock += plan.duration
            if self.current is None:
                self.state = "done"
                last = self.plans[-1]
                self._event("done", last, f"executed {len({p.skill_index for p in self.plans})} skills")
                # the robot stays where the last skill ended (where the person left it, after a hand-over),
                # without pushing on
                end = obs.pose if last.kind == "handover" else last.pose[-1]
                cmd = {"t": obs.t, "p": end[:3].tolist(), "q": (end[3:] / np.linalg.norm(end[3:])).tolist()}
                if self._gripper is not None:
                    cmd["gripper"] = self._gripper
                return cmd
            if plan.kind == "handover":
                self._rejoin(obs)
            return self._update(obs, 0.0)
        pose, wrench = (self._dragged(obs), None) if plan.kind == "handover" else plan.at(tau)
        if self._last is not None and step > 0 and plan.kind != "handover":
            jump = float(np.linalg.norm(pose[:3] - self._last[0][:3]))
            if jump > MAX_TARGET_STEP_M:
                # the plan's path is straight over one step: go as far along it as the cap allows
                tau = self._tau = tau - step * (1.0 - MAX_TARGET_STEP_M / jump)
                pose, wrench = plan.at(tau)
        clock = self._clock + min(tau, plan.duration)
        if self._last is not None:
            # a command follows the previous one by a control period at least (plans meet within NEAR)
            dt = max(clock - self._last[1], 1.0 / RATE_HZ)
            check_step(self._last[0][:3], self._last[0][3:], pose[:3], pose[3:], dt, self.limits)
        self._last = (pose, clock)
        cmd: dict[str, Any] = {"t": obs.t, "p": pose[:3].tolist(), "q": pose[3:].tolist()}
        if wrench is not None:
            cmd["wrench"] = wrench.tolist()
        if plan.stiffness is not None:
            cmd["stiffness"] = plan.stiffness.tolist()
        if self._gripper is not None:
            cmd["gripper"] = self._gripper
        return cmd

    def _dragged(self, obs: Observation) -> np.ndarray:
        """The hand-over's target, moved toward the tool where the person holds it further from the target than
        `HANDOVER_DRAG_M` / `HANDOVER_DRAG_RAD`, by what exceeds that."""
        hold = self._hold
        d = obs.pose[:3] - hold[:3]
        dist = float(np.linalg.norm(d))
        if dist > HANDOVER_DRAG_M:
            hold[:3] += d * (1.0 - HANDOVER_DRAG_M / dist)
        q = obs.pose[3:] / np.linalg.norm(obs.pose[3:])
        q = q if float(np.dot(q, hold[3:])) >= 0 else -q
        angle = 2 * float(np.arccos(np.clip(abs(float(np.dot(q, hold[3:]))), 0.0, 1.0)))
        if angle > HANDOVER_DRAG_RAD:
            u = 1.0 - HANDOVER_DRAG_RAD / angle  # normalised linear blend: close enough to slerp for one step
            hold[3:] = hold[3:] + u * (q - hold[3:])
            hold[3:] /= np.linalg.norm(hold[3:])
        return hold.copy()

    def _rejoin(self, obs: Observation) -> None:
        """After a hand-over: the next skill is joined from where the robot is now (the person may have moved
        it), not from where the hand-over held it; its first status is `running` again."""
        here = obs.pose.copy()
        here[3:] /= np.linalg.norm(here[3:])
        self._last = (here, self._clock)  # the next target starts here: no step from the soft hold's target
        self._reported = -2
        nxt = self.current
        planned = nxt.kind == "transition"
        move = rejoin(nxt.skill_index, nxt.label, here, nxt.pose[-1] if planned else nxt.pose[0], self.limits)
        if planned:
            self.plans[self._i:self._i + 1] = [] if move is None else [move]
        elif move is not None:
            self.plans.insert(self._i, move)

    def _plan_over(self, plan: SkillPlan, tau: float, obs: Observation) -> bool:
        if plan.kind == "handover":
            return self._handed_back is not None
        if tau < plan.duration:
            return False
        if plan.kind != "gripper":
            return True
        settled = obs.status != 0 and (self._seen_moving or tau > plan.duration + GRIPPER_START_S)
        if not settled and tau > plan.duration + GRIPPER_TIMEOUT_S:
            log.warning("%s: the gripper did not settle in time; going on", skill_ref(plan.skill_index, plan.label))
            return True
        return settled


def handover_message(plan: SkillPlan, timeout_s: float) -> str:
    """What the person is told while a hand-over waits for them."""
    return (f"{skill_ref(plan.skill_index, plan.label)}: the robot holds softly; guide it by hand, then press the "
            f"teach pedal or CONTINUE on the page (within {timeout_s:g} s)")


def handover_timeout_message(plan: SkillPlan, timeout_s: float, last: bool) -> str:
    """Why the run stopped when nobody took the hand-over (`last`: no skill follows it), and how to go on."""
    nxt = skill_number(plan.skill_index) + 1
    go_on = ("It was the last skill." if last else f"To go on from the next skill, run from skill {nxt} (`intap run "
             f"--from {nxt}`, or tap skill {nxt} on the page, then PLAY).")
    return (f"{skill_ref(plan.skill_index, plan.label)}: nobody said the hand-over was done within {timeout_s:g} s "
            f"(no teach pedal, no CONTINUE); the run stopped and the robot holds where it is. {go_on}")


def hold_command(obs: Observation) -> dict[str, Any]:
    """Stay where the robot is measured, without force."""
    return {"t": obs.t, "p": obs.pose[:3].tolist(), "q": (obs.pose[3:] / np.linalg.norm(obs.pose[3:])).tolist()}
