"""The simulated person who guides the robot by hand: knobs, profiles of several people, and the behaviour.

A `Teacher` runs a scenario plan (a list of `Step`s from `scenarios.py`) as a generator that is woken once
per control tick (50 Hz, a person's feedback is slower than that anyway). Each tick it reads what a person
would sense (`Observation`: pose, the contact force felt through the robot, the gripper) and sets its hand:
a target pose the flange is pulled to, a hand force, a push on the gripper (User Interaction), the two
pedals. It also states its `intent` (the contact skill it is doing); the ground truth takes the skill
boundaries from the physics (`runner.TruthTracker`), the intent only names what a contact is for.

Human variability: speed, force level, tremor (1-3 Hz), hesitations in moves, approach angle, forceful
set-downs (the surplus Press before a Place, thesis section 5.5) and energetic starts of contact skills
(the over-segmentation of thesis section 3.2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from services.sensor_sim import model as mdl
from services.sensor_sim.cell import CellConfig
from shared import skills
from shared.physics import min_jerk
from shared.robot_limits import slerp

TICK = 0.02  # s, the teacher's control period
#: a plan step that is no skill: hold the tool still in one orientation (the tool calibration motion); a plan
#: made only of these is no demonstration (the teach pedal is not pressed)
CALIBRATION_POSE = "calibration_pose"
#: m, how far the hand's target runs ahead of a tool that friction holds back while pushing along a surface,
#: beyond the stretch of the hand's spring that friction takes (`FRICTION_FELT`)
MAX_LEAD = 0.01
#: the friction a person pushes against along a surface, as a share of the push into it: the stickiest surface
#: of the simulated cells (`scenarios._friction`, 0.35-0.9); the hand runs that much further ahead (at the
#: hand's stiffness, the cell's usual coupling) so that the tool slides on any of them, and comes back as the
#: push ends
FRICTION_FELT = 0.9
HAND_STIFFNESS = CellConfig().stiffness[0]
Script = Generator[None, None, None]


@dataclass(frozen=True)
class TeacherKnobs:
    """How a person demonstrates; each field: meaning, documented range, default."""

    speed: float = 1.0  # scale of free-motion speed; 0.4..2.0; 1.0: peak 0.2..0.4 m/s
    force: float = 1.0  # scale of contact forces; 0.5..2.0; 1.0: Press 10..20 N, Slide 6..14 N
    tremor: float = 1.0  # scale of the 1-3 Hz hand tremor; 0..3; 1.0: ~0.6 mm and ~4 % of the force
    hesitation: float = 0.3  # probability that a move pauses midway; 0..1
    approach_angle: float = 6.0  # std of the tool tilt in degrees; 0..20
    forceful_setdown: float = 0.3  # probability a set-down is pushed into the table (a surplus Press); 0..1
    energetic_start: float = 0.3  # probability a contact skill starts with a fast approach and overshoot; 0..1
    duration: float = 1.0  # scale of how long contact skills last; 0.5..2.0
    pause: float = 1.0  # scale of the pauses between skills; 0..3

    def __post_init__(self) -> None:
        ranges = {"speed": (0.4, 2.0), "force": (0.5, 2.0), "tremor": (0.0, 3.0), "hesitation": (0.0, 1.0),
                  "approach_angle": (0.0, 20.0), "forceful_setdown": (0.0, 1.0), "energetic_start": (0.0, 1.0),
                  "duration": (0.5, 2.0), "pause": (0.0, 3.0)}
        for name, (lo, hi) in ranges.items():
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"teacher knob {name}={v!r} is outside its range [{lo:g}, {hi:g}]")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class TeacherProfile:
    """One simulated person: a name and their usual knobs."""

    name: str
    knobs: TeacherKnobs


#: several people: a careful one, a quick and forceful one, a hesitant one with tremor, an average one
PROFILES: tuple[TeacherProfile, ...] = (
    TeacherProfile("anna", TeacherKnobs(speed=0.8, force=0.9, tremor=0.7, hesitation=0.2, approach_angle=4.0,
                                        forceful_setdown=0.1, energetic_start=0.1, duration=1.2, pause=1.2)),
    TeacherProfile("ben", TeacherKnobs(speed=1.5, force=1.3, tremor=1.0, hesitation=0.1, approach_angle=9.0,
                                       forceful_setdown=0.7, energetic_start=0.6, duration=0.8, pause=0.6)),
    TeacherProfile("chen", TeacherKnobs(speed=0.9, force=1.0, tremor=2.0, hesitation=0.6, approach_angle=6.0,
                                        forceful_setdown=0.3, energetic_start=0.3, duration=1.0, pause=1.5)),
    TeacherProfile("dana", TeacherKnobs()),
)


def profile(name: str) -> TeacherProfile:
    for p in PROFILES:
        if p.name == name:
            return p
    raise ValueError(f"unknown teacher profile {name!r}; expected one of: {', '.join(p.name for p in PROFILES)}")


@dataclass(frozen=True)
class Step:
    """One skill of a plan. `target`: object or fixture name; `at`: (x, y[, yaw]) where relevant."""

    skill: str
    target: str | None = None
    at: tuple[float, ...] | None = None
    then_slide: bool = False  # a Press followed by a Slide without breaking contact
    forceful: bool | None = None  # a Place: force a forceful set-down (None: the knob decides)
    #: further parameters: "to"/"slide_to" (x, y) slide end, "on" surface of a Place, "force" (N) of a Press
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Observation:
    """What the person senses at one tick."""

    t: float
    pose: np.ndarray  # (7,) tool-centre pose
    contact: np.ndarray  # (6,) contact wrench felt, base frame: force on the tool, tool weight removed
    in_contact: bool
    status: int
    width: float
    objects: dict[str, np.ndarray]  # name -> (7,) pose of each movable object


@dataclass
class HandAction:
    """What the person does at one tick."""

    p: np.ndarray
    q: np.ndarray
    wrench: np.ndarray  # (6,) hand force and torque at the TCP, base frame
    stiffness: np.ndarray | None  # (6,) how stiffly the hand holds, None: the usual grip
    push: np.ndarray | None  # (6,) a push on the gripper below the sensor (User Interaction)
    pedals: list[str]
    intent: str | None  # the contact skill being performed, if any
    intent_seq: int  # counts the contact skills begun: a new skill, even of the same kind, has a new number


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def tool_quat(yaw: float, tilt_x: float = 0.0, tilt_y: float = 0.0) -> np.ndarray:
    """Tool orientation: pointing down, turned by `yaw` about the vertical, tilted about base x and y."""
    qz = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    qx = np.array([math.cos(tilt_x / 2), math.sin(tilt_x / 2), 0, 0])
    qy = np.array([math.cos(tilt_y / 2), 0, math.sin(tilt_y / 2), 0])
    return _quat_mul(_quat_mul(_quat_mul(qx, qy), qz), np.array(mdl.DOWN_Q))



@dataclass
class HandTaker:
    """The simulated person taking the robot's hand-over in an execution (a User Interaction: the executor
    holds softly and waits): after a reaction time they push the gripper sideways, which guides the soft hold
    some centimetres (4-5 N against its 3 N pull), let go, and press the teach pedal.
    `cancel` (the executor stopped waiting first): they let go without pressing."""

    t0: float  # s, robot time the hand-over began
    direction: np.ndarray  # (3,) unit, base frame: where they push the tool
    force: float = 4.5  # N
    react_s: float = 0.6
    ramp_s: float = 0.4  # the push rises and falls over this long
    hold_s: float = 0.5  # pushing at full force
    after_s: float = 0.4  # from letting go (the push has fallen) to the pedal
    pressed: bool = False
    _release_t: float | None = None

    @classmethod
    def draw(cls, t0: float, rng: np.random.Generator) -> HandTaker:
        a = float(rng.uniform(0.0, 2 * math.pi))
        return cls(t0, np.array([math.cos(a), math.sin(a), 0.0]), force=float(rng.uniform(4.0, 5.0)))

    @property
    def release_t(self) -> float:
        return self._release_t if self._release_t is not None else self.t0 + self.react_s + self.ramp_s + self.hold_s

    @property
    def pedal_t(self) -> float:
        return self.release_t + self.ramp_s + self.after_s

    def cancel(self, t: float) -> None:
        if self._release_t is None:
            self._release_t = t
            self.pressed = True  # no pedal any more

    def done(self, t: float) -> bool:
        return t >= (self.release_t + self.ramp_s if self._release_t is not None else self.pedal_t)

    def act(self, t: float) -> tuple[np.ndarray | None, bool]:
        """The push on the gripper at robot time t ([force, torque] at the TCP, None: hands off) and whether
        the teach pedal is pressed now."""
        pedal = not self.pressed and t >= self.pedal_t
        self.pressed |= pedal
        level = (min_jerk((t - self.t0 - self.react_s) / self.ramp_s)
                 * (1.0 - min_jerk((t - self.release_t) / self.ramp_s)))
        if level <= 0.0:
            return None, pedal
        return np.concatenate([self.direction * self.force * level, np.zeros(3)]), pedal


class Teacher:
    """A simulated person performing `plan` in a cell with `layout`; all randomness from `rng`."""

    def __init__(self, plan: list[Step], layout: mdl.Layout, knobs: TeacherKnobs, rng: np.random.Generator,
                 start_pose: np.ndarray) -> None:
        self.plan = plan
        self.layout = layout
        self.k = knobs
        self.rng = rng
        self.p = start_pose[:3].copy()
        self.q = start_pose[3:].copy()
        self.wrench = np.zeros(6)
        self.stiffness: np.ndarray | None = None
        self.push: np.ndarray | None = None
        self.intent: str | None = None
        self.intent_seq = 0
        self._pedals: list[str] = []
        self.obs: Observation | None = None
        self.done = False
        self.yaw = 0.0
        # tremor: two sinusoids per axis at 1-3 Hz, random phases; amplitude from the knob
        self._trem_f = rng.uniform(1.0, 3.0, (2, 4))
        self._trem_ph = rng.uniform(0, 2 * math.pi, (2, 4))
        self._trem_a = knobs.tremor * 0.0004
        self._script: Iterator[None] = self._run()

    # ----- the tick ------------------------------------------------------------------------------------
    def act(self, obs: Observation) -> HandAction:
        """Advance the person by one tick, given what they sense now."""
        self.obs = obs
        if not self.done:
            try:
                next(self._script)
            except StopIteration:
                self.done = True
        pedals, self._pedals = self._pedals, []
        return HandAction(p=self.p + self._tremor(obs.t)[:3], q=self.q, wrench=self.wrench.copy(),
                          stiffness=self.stiffness, push=None if self.push is None else self.push.copy(),
                          pedals=pedals, intent=self.intent, intent_seq=self.intent_seq)

    def _tremor(self, t: float) -> np.ndarray:
        return self._trem_a * np.sin(2 * math.pi * self._trem_f * t + self._trem_ph).sum(0)

    def _force_tremor(self, t: float) -> float:
        return 0.04 * self.k.tremor * float(self._tremor(t)[3] / max(self._trem_a, 1e-9)) / 2

    # ----- building blocks -----------------------------------------------------------------------------
    def _u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def _wait(self, seconds: float) -> Script:
        for _ in range(max(1, round(seconds / TICK))):
            yield

    def _pause(self) -> Script:
        yield from self._wait(self._u(0.1, 0.4) * self.k.pause + 0.05)

    def _pedal(self, name: str) -> Script:
        self._pedals.append(name)
        yield

    def _peak_speed(self) -> float:
        return min(0.5, max(0.1, self.k.speed * self._u(0.2, 0.4)))

    def _move(self, p: np.ndarray, q: np.ndarray | None = None, speed: float | None = None,
              hesitate: bool = True) -> Script:
        """Minimum-jerk hand motion to p (and q), possibly with a hesitation midway."""
        p0, q0 = self.p.copy(), self.q.copy()
        q1 = q0 if q is None else q
        dist = float(np.linalg.norm(p - p0))
        ang = 2 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))
        v = speed or self._peak_speed()
        # a minimum-jerk move of length D in T peaks at 5.77 D / T^2: short moves are slower, as people's
        # are, so the tool's inertia stays well below the contact threshold on the sensor
        a_max, alpha_max = min(1.2, 0.95 * math.sqrt(self.k.speed)), 8.0
        duration = max(0.25, 1.875 * dist / v, ang / 1.2, math.sqrt(5.77 * dist / a_max),
                       math.sqrt(5.77 * ang / alpha_max))
        stop_at = None
        if hesitate and dist > 0.08 and self.rng.random() < self.k.hesitation:
            stop_at = self._u(0.35, 0.7)
        n = max(1, round(duration / TICK))
        for i in range(1, n + 1):
            s = min_jerk(i / n) if stop_at is None else self._hesitant(i / n, stop_at)
            self.p = p0 + s * (p - p0)
            self.q = slerp(q0, q1, s)
            yield
            if stop_at is not None and abs(i / n - stop_at) < 0.5 / n:
                yield from self._wait(self._u(0.2, 0.7))

    @staticmethod
    def _hesitant(s: float, stop: float) -> float:
        """Two minimum-jerk halves meeting at rest at `stop` (the pause itself is added by the caller)."""
        if s <= stop:
            return stop * min_jerk(s / stop)
        return stop + (1 - stop) * min_jerk((s - stop) / (1 - stop))

    def _tilted(self, yaw: float | None = None) -> np.ndarray:
        sd = math.radians(self.k.approach_angle)
        if yaw is not None:
            self.yaw = yaw
        else:
            self.yaw = float(np.clip(self.yaw + self.rng.normal(0, 0.15), -0.6, 0.6))
        return tool_quat(self.yaw, float(np.clip(self.rng.normal(0, sd), -2.5 * sd, 2.5 * sd)),
                         float(np.clip(self.rng.normal(0, sd), -2.5 * sd, 2.5 * sd)))

    def _transit(self, p: np.ndarray, q: np.ndarray) -> Script:
        """Lift, travel above p, and come down to p: how a person carries a tool between places."""
        safe = max(self.p[2], p[2]) + self._u(0.04, 0.10)
        if self.p[2] < safe - 0.03:
            yield from self._move(np.array([self.p[0], self.p[1], safe - self._u(0.0, 0.02)]), hesitate=False)
        above = np.array([p[0], p[1], max(p[2] + 0.04, safe)])
        yield from self._move(above, q)
        yield from self._move(p, q, hesitate=False)

    def _approach(self, direction: np.ndarray, speed: float, max_dist: float) -> Script:
        """Move the hand along `direction` until contact is felt (or max_dist)."""
        step = direction * speed * TICK
        for _ in range(int(max_dist / (speed * TICK))):
            if self.obs is not None and self.obs.in_contact:
                self.p = self.obs.pose[:3].copy()  # a person stops where the touch is felt
                return
            self.p = self.p + step
            yield

    def _begin(self, label: str) -> None:
        """Start a contact skill (the truth takes its start from the physics, not from here)."""
        self.intent = label
        self.intent_seq += 1

    def _felt(self, normal: np.ndarray) -> float:
        return float(np.dot(self.obs.contact[:3], normal)) if self.obs is not None else 0.0

    def _hold_force(self, normal: np.ndarray, profile: Callable[[float], float], duration: float,
                    path: Callable[[float], np.ndarray] | None = None,
                    normal_of: Callable[[np.ndarray], np.ndarray] | None = None, keep: bool = False) -> Script:
        """Push with force profile(tau) along -normal for `duration`, the hand following `path(tau)`.

        The person feels the contact force and corrects (a PI loop on the felt force along the normal).
        `normal_of(p)` updates the normal from the tool position (curved outlines).
        """
        n_ticks = max(1, round(duration / TICK))
        integral = 0.0
        base = self.p.copy()
        for i in range(n_ticks):
            tau = i * TICK
            if normal_of is not None:
                normal = normal_of(self.obs.pose[:3])
            want = max(0.0, profile(tau) * (1 + self._force_tremor(self.obs.t)))
            err = want - self._felt(normal) if self.obs.in_contact else 0.0
            integral = float(np.clip(integral + 2.5 * TICK * err, -0.5 * want - 2, 0.5 * want + 2))
            cmd = max(0.0, want + 0.3 * err + integral)
            if not self.obs.in_contact and float(np.dot(base - self.obs.pose[:3], normal)) > 0.005:
                # the surface gave way (slipped off an edge, not a bounce): a person stops pushing into nothing
                integral, cmd = 0.0, 0.0
                base = self.obs.pose[:3].copy()
                self.p = base
            self.wrench = np.concatenate([-normal * cmd, np.zeros(3)])
            if path is not None:
                p = path(tau)
                # along the normal the hand stays where the contact is: the spring does not push (on a curved
                # outline the contact moves, so the hand follows the tool, not the first touch)
                at = self.obs.pose[:3] if normal_of is not None else base
                p = p - normal * float(np.dot(p - at, normal))
                # the hand leads the tool by a little, at the pace friction lets it follow: never so far
                # ahead that the tool would snap after it once the push (and the friction) ends
                lead = p - self.obs.pose[:3]
                lead -= normal * float(np.dot(lead, normal))
                n_lead = float(np.linalg.norm(lead))
                cap = MAX_LEAD + FRICTION_FELT * cmd / HAND_STIFFNESS
                if n_lead > cap:
                    p = p - lead * (1 - cap / n_lead)
                self.p = p
            yield
        if not keep:
            self.wrench = np.zeros(6)

    def _ramp_profile(self, level: float, hold: float, energetic: bool,
                      fall: bool = True) -> tuple[Callable[[float], float], float]:
        """A person's force over time: a rise, a hold (maybe with a hesitant dip), a release.

        The rise is a critically damped response (10-90 % in 0.1-0.35 s): it starts gently, not as a
        step, and passes the low forces quickly. An energetic start rises in 0.05-0.12 s and overshoots
        by 30-70 %. The release takes 0.1-0.25 s; with `fall=False` the force stays at the end."""
        tau_r = self._u(0.03, 0.1)
        rise = 5 * tau_r
        release = self._u(0.1, 0.25) if fall else 0.0
        over, over_t = (self._u(1.3, 1.7), self._u(0.15, 0.35)) if energetic else (1.0, 0.0)
        if energetic:
            rise = self._u(0.05, 0.12)
        dip_t = self._u(0.3, 0.7) * hold if self.rng.random() < self.k.hesitation else -1.0
        total = rise + hold + release

        def f(tau: float) -> float:
            if energetic and tau < over_t:  # a burst on top of a fast rise
                return level * ((over - 1) * math.sin(math.pi * tau / over_t) + min_jerk(tau / rise))
            if tau < rise:
                x = tau / tau_r if not energetic else 5 * tau / rise
                v = level * (1 - (1 + x) * math.exp(-x))
            elif tau < rise + hold or not fall:
                v = level
                if dip_t > 0 and abs(tau - rise - dip_t) < 0.25:
                    v *= 1 - 0.3 * math.cos(math.pi * (tau - rise - dip_t) / 0.5)
            else:
                v = level * (1 - min_jerk((tau - rise - hold) / release))
            return v

        return f, total

    # ----- skills ------------------------------------------------------------------------------------------
    def _energetic(self) -> bool:
        return bool(self.rng.random() < self.k.energetic_start)

    def _contact_height(self, surface_z: float) -> float:
        """TCP height at which the tool (or the held object) touches a surface at surface_z."""
        held = self._held()
        return surface_z + (mdl.OBJECTS[held].grasp_height if held else 0.0)

    def _held(self) -> str | None:
        return self._holding

    def _press(self, xy: np.ndarray, surface_z: float, then_slide: bool = False,
               slide_to: np.ndarray | None = None, force: float | None = None) -> Script:
        z_c = self._contact_height(surface_z)
        energetic = self._energetic()
        yield from self._transit(np.array([xy[0], xy[1], z_c + self._u(0.02, 0.05)]), self._tilted())
        self._begin(skills.PRESS)
        speed = self._u(0.08, 0.15) if energetic else self._u(0.015, 0.04)
        yield from self._approach(np.array([0, 0, -1.0]), speed, 0.12)
        level = self.k.force * self._u(10, 20) if force is None else force
        hold = self.k.duration * self._u(1.0, 2.2)
        prof, total = self._ramp_profile(level, hold, energetic)
        up = np.array([0, 0, 1.0])
        if not then_slide:
            yield from self._hold_force(up, prof, total)
            yield from self._lift()
            return
        # press, then slide from there without breaking contact
        rise_hold = total - 0.35
        yield from self._hold_force(up, lambda tau: prof(min(tau, rise_hold * 0.8)), rise_hold)
        yield from self._slide_from_here(slide_to, level * self._u(0.6, 0.9), energetic=False, ramp_in=False)

    def _slide(self, xy: np.ndarray, surface_z: float, to: np.ndarray) -> Script:
        z_c = self._contact_height(surface_z)
        energetic = self._energetic()
        yield from self._transit(np.array([xy[0], xy[1], z_c + self._u(0.02, 0.04)]), self._tilted())
        self._begin(skills.SLIDE)
        speed = self._u(0.06, 0.12) if energetic else self._u(0.015, 0.04)
        yield from self._approach(np.array([0, 0, -1.0]), speed, 0.12)
        yield from self._slide_from_here(to, self.k.force * self._u(6, 14), energetic, ramp_in=True)

    def _slide_from_here(self, to: np.ndarray, level: float, energetic: bool, ramp_in: bool) -> Script:
        up = np.array([0, 0, 1.0])
        if ramp_in:
            prof, _ = self._ramp_profile(level, 10.0, energetic)
            yield from self._hold_force(up, prof, self._u(0.3, 0.6))
        if self.intent != skills.SLIDE:
            self._begin(skills.SLIDE)
        start = self.p.copy()
        end = np.array([to[0], to[1], start[2]])
        strokes = int(self.rng.integers(1, 3))
        length = float(np.linalg.norm(end - start)) * strokes
        duration = max(0.6, 1.875 * length / (self.k.speed * self._u(0.06, 0.15))) * min(1.3, self.k.duration)

        def path(tau: float) -> np.ndarray:
            s = min_jerk(tau / duration) * strokes
            k, frac = int(s), s - int(s)
            a, b = (start, end) if k % 2 == 0 else (end, start)
            if k >= strokes:
                return start if strokes % 2 == 0 else end
            return a + frac * (b - a)

        fall = self._u(0.1, 0.25)

        def prof(tau: float) -> float:
            return level if tau < duration else level * (1 - min_jerk((tau - duration) / fall))

        yield from self._hold_force(up, prof, duration + fall, path)
        yield from self._lift()

    def _lift(self) -> Script:
        self.wrench = np.zeros(6)
        # the hand comes off as the push ends (it does not rest on the surface before it starts to lift)
        self.p = self.p + np.array([0, 0, self._u(0.0015, 0.003)])
        yield from self._move(self.p + np.array([0, 0, self._u(0.03, 0.06)]), speed=self._u(0.05, 0.15),
                              hesitate=False)
        self.intent = None

    def _contour(self, centre: np.ndarray, radius: float) -> Script:
        """Press sideways against the disc's outline and follow it along an arc."""
        a0 = self._u(-math.pi, math.pi)
        sweep = self._u(0.8, 2.2) * (1 if self.rng.random() < 0.5 else -1)
        r_c = radius + 0.012
        h = self._u(0.012, 0.03)
        radial = np.array([math.cos(a0), math.sin(a0), 0.0])
        energetic = self._energetic()
        yield from self._transit(np.array([*(centre[:2] + radial[:2] * (r_c + self._u(0.02, 0.04))), h]),
                                 self._tilted())
        self._begin(skills.CONTOUR)
        yield from self._approach(-radial, self._u(0.06, 0.1) if energetic else self._u(0.015, 0.035), 0.08)
        level = self.k.force * self._u(6, 12)
        duration = max(1.0, abs(sweep) * r_c / (self.k.speed * self._u(0.03, 0.07))) * min(1.5, self.k.duration)
        rise, fall = self._u(0.25, 0.5), self._u(0.1, 0.25)
        prof0, _ = self._ramp_profile(level, duration, energetic, fall=False)  # the fall is below

        def prof(tau: float) -> float:
            return prof0(tau) if tau < rise + duration else level * (1 - min_jerk((tau - rise - duration) / fall))

        def path(tau: float) -> np.ndarray:
            a = a0 + sweep * min_jerk((tau - rise) / duration) if tau > rise else a0
            return np.array([centre[0] + r_c * math.cos(a), centre[1] + r_c * math.sin(a), h])

        def normal_of(p: np.ndarray) -> np.ndarray:
            v = np.array([p[0] - centre[0], p[1] - centre[1], 0.0])
            return v / max(1e-6, float(np.linalg.norm(v)))

        yield from self._hold_force(radial, prof, rise + duration + fall, path, normal_of)
        self.wrench = np.zeros(6)
        out = normal_of(self.p)
        self.p = self.p + out * self._u(0.0015, 0.003)  # the hand comes off as the push ends
        yield from self._move(self.p + out * self._u(0.03, 0.05), speed=self._u(0.05, 0.12), hesitate=False)
        self.intent = None

    def _peg_in_hole(self, hole: tuple[float, float, float]) -> Script:
        """Find the hole by feel, push the peg down its snug sprung liner, seat it, keep pushing until the release.

        As a person does it: the peg comes down a few millimetres off and lands on the chamfer or the liner's
        ribs; pressing lightly, the hand slides it over to the hole (small lateral forces); then it pushes
        the peg down against the ribs' friction, easing off when the resistance grows past what feels right,
        and gives a short seating push on the hole's bottom. The contact forces are MuJoCo's."""
        hx, hy, yaw = hole
        grasp = mdl.OBJECTS["peg"].grasp_height
        z_top = mdl.HOLE_HEIGHT + grasp  # tcp height with the peg's bottom at the top of the hole
        seated = z_top - mdl.HOLE_DEPTH
        e = self._u(0.001, 0.005)  # the person's aim is a few millimetres off
        ang = self._u(-math.pi, math.pi)
        centre = np.array([hx, hy])
        aim = centre + e * np.array([math.cos(ang), math.sin(ang)])
        q = tool_quat(self._nearest_yaw(yaw), *(self.rng.normal(0, math.radians(1.0), 2)))
        yield from self._transit(np.array([aim[0], aim[1], z_top + self._u(0.01, 0.025)]), q)
        self._begin(skills.PEG_IN_HOLE)
        k_lat = self._u(150, 300)
        self.stiffness = np.array([k_lat, k_lat, 800.0, 6.0, 6.0, 6.0])
        yield from self._approach(np.array([0, 0, -1.0]), self._u(0.012, 0.025), 0.05)
        self.stiffness = np.array([3 * k_lat, 3 * k_lat, 800.0, 6.0, 6.0, 6.0])  # firmer, to slide it over
        # the search: a light push while the hand slides the peg over to where the hole is felt
        light = self.k.force * self._u(6, 9)
        search = self._u(0.3, 0.7)
        wiggle, w_f = self._u(0.0003, 0.0008), self._u(1.5, 3.0)
        z_c = self.p[2]
        for i in range(1, round(search / TICK) + 1):
            tau = i * TICK
            s = min_jerk(tau / search)
            xy = aim + s * (centre - aim) + wiggle * (1 - s) * np.array(
                [math.cos(2 * math.pi * w_f * tau), math.sin(2 * math.pi * w_f * tau)])
            self.p = np.array([xy[0], xy[1], z_c])
            self.wrench = np.array([0, 0, -light * min(1.0, tau / 0.1), 0, 0, 0])
            yield
        # the insertion: the hand leads the peg down at its pace, but never winds up more than a capped force
        self.stiffness = np.array([k_lat, k_lat, 800.0, 6.0, 6.0, 6.0])
        speed = self._u(0.008, 0.016)
        cap = self.k.force * self._u(15, 19)
        ff = light
        lead_max = max(0.0, cap - ff) / 800.0
        z = self.obs.pose[2]
        for _ in range(round(3.0 / TICK)):
            z = max(z - speed * TICK, self.obs.pose[2] - lead_max)
            self.p = np.array([centre[0], centre[1], z])
            self.wrench = np.array([0, 0, -ff, 0, 0, 0])
            yield
            if self.obs.pose[2] < seated + 0.0015:
                break
        self.p[2] = self.obs.pose[2]
        level = self.k.force * self._u(10, 16)
        prof0, total = self._ramp_profile(level, self.k.duration * self._u(0.4, 1.0), False, fall=False)

        def prof(tau: float) -> float:  # from the insertion's push on to the seating push
            return ff + (level - ff) * prof0(tau) / level

        yield from self._hold_force(np.array([0, 0, 1.0]), prof, total, keep=True)
        # still pushing while the other hand works the gripper pedal (`_let_go` ends it)
        self.wrench = np.array([0, 0, -level * self._u(0.7, 0.9), 0, 0, 0])

    def _let_go(self) -> None:
        """Stop pushing and holding stiffly: the hand relaxes as the gripper lets go."""
        self.wrench = np.zeros(6)
        self.stiffness = None
        self.intent = None

    def _user(self) -> Script:
        """The person pushes the gripper (below the sensor) while holding the robot with the other hand."""
        yield from self._move(self.p + np.array([self._u(-0.05, 0.05), self._u(-0.05, 0.05), self._u(0.0, 0.05)]))
        yield from self._pause()
        pushes = int(self.rng.integers(1, 3))
        self._begin(skills.USER)
        self.stiffness = np.array([700, 700, 700, 15, 15, 15.0])
        energetic = self._energetic()
        level = min(25.0, self.k.force * self._u(8, 18))
        hold = self.k.duration * self._u(0.4, 1.2) * pushes
        prof, total = self._ramp_profile(level, hold, energetic)
        # one push, or two in different directions: the hand turns its push without letting go
        dirs = [self.rng.normal(0, 1, 3) * np.array([1, 1, 0.4]) for _ in range(pushes)]
        twists = [self.rng.normal(0, 0.4, 3) for _ in range(pushes)]
        turn_at, turn = self._u(0.4, 0.6) * total, self._u(0.15, 0.3)
        for i in range(round(total / TICK)):
            tau = i * TICK
            w = 0.0 if pushes == 1 else min_jerk((tau - turn_at) / turn + 0.5)
            d = (1 - w) * dirs[0] + w * dirs[-1]
            d /= max(1e-9, float(np.linalg.norm(d)))
            f = max(0.05, prof(tau) * (1 + self._force_tremor(self.obs.t)))
            self.push = np.concatenate([d * f, ((1 - w) * twists[0] + w * twists[-1]) * f / 20])
            yield
        self.push = None
        self.intent = None
        self.stiffness = None

    def _nearest_yaw(self, yaw: float) -> float:
        """The object's yaw modulo 90 degrees closest to the hand's current one (a box grips four ways)."""
        k = round((self.yaw - yaw) / (math.pi / 2))
        return yaw + k * math.pi / 2

    def _pick(self, name: str) -> Script:
        pose = self.obs.objects[name]
        spec = mdl.OBJECTS[name]
        yaw = 2 * math.atan2(pose[6], pose[3])
        q = tool_quat(self._nearest_yaw(yaw), *(self.rng.normal(0, math.radians(1.5), 2)))
        grasp = np.array([pose[0], pose[1], pose[2] + spec.grasp_height + self._u(-0.003, 0.003)])
        yield from self._transit(grasp + np.array([0, 0, self._u(0.03, 0.06)]), q)
        yield from self._move(grasp, q, speed=self._u(0.05, 0.12), hesitate=False)
        yield from self._wait(self._u(0.2, 0.5) * self.k.pause + 0.1)
        yield from self._pedal("gripper")
        yield from self._wait(0.1)
        while self.obs.status == 0:
            yield
        self._holding = name if self.obs.status == 1 else None
        yield from self._wait(self._u(0.1, 0.4))
        yield from self._move(self.p + np.array([0, 0, self._u(0.04, 0.08)]), speed=self._u(0.08, 0.2),
                              hesitate=False)

    def _place(self, name: str, at: tuple[float, ...], surface_z: float, forceful: bool | None) -> Script:
        spec = mdl.OBJECTS[name]
        yaw = at[2] if len(at) > 2 else self.yaw
        q = tool_quat(self._nearest_yaw(yaw), *(self.rng.normal(0, math.radians(1.5), 2)))
        z_c = surface_z + spec.grasp_height
        forceful = bool(self.rng.random() < self.k.forceful_setdown) if forceful is None else forceful
        yield from self._transit(np.array([at[0], at[1], z_c + self._u(0.015, 0.03)]), q)
        if forceful:
            self._begin(skills.PRESS)
            yield from self._approach(np.array([0, 0, -1.0]), self._u(0.08, 0.15), 0.08)
            level = self.k.force * self._u(8, 18)
            prof, total = self._ramp_profile(level, self._u(0.15, 0.5), True)
            # the burst eases to a holding push that keeps the object down until the gripper lets go
            hold = max(6.5, 0.5 * level)

            def held_down(tau: float) -> float:
                return max(prof(tau), hold * min_jerk(tau / 0.1))

            yield from self._hold_force(np.array([0, 0, 1.0]), held_down, total, keep=True)
        else:
            yield from self._approach(np.array([0, 0, -1.0]), self._u(0.008, 0.018), 0.08)
            self.p[2] = self.obs.pose[2] + 0.0005
        yield from self._wait(self._u(0.2, 0.5) * self.k.pause + 0.1)
        self.wrench = np.zeros(6)
        self.intent = None
        yield from self._open_or_close()
        self._holding = None
        yield from self._move(self.p + np.array([0, 0, self._u(0.04, 0.08)]), speed=self._u(0.06, 0.15),
                              hesitate=False)

    def _calibration_pose(self, step: Step) -> Script:
        """Turn the tool to one orientation above the table, hold it still there, as the estimator asks."""
        e = step.extra
        q = tool_quat(float(e.get("yaw", 0.0)), float(e.get("tilt_x", 0.0)), float(e.get("tilt_y", 0.0)))
        p = np.array(step.at[:3] if step.at is not None and len(step.at) >= 3 else mdl.HOME_P, float)
        yield from self._move(p, q, speed=self._u(0.1, 0.2), hesitate=False)
        yield from self._wait(float(e.get("hold", 1.0)))

    def _open_or_close(self) -> Script:
        yield from self._pedal("gripper")
        yield from self._wait(0.1)
        while self.obs.status == 0:
            yield
        yield from self._wait(self._u(0.1, 0.3))

    def _gripper_in_air(self) -> Script:
        yield from self._move(self.p + np.array([self._u(-0.04, 0.04), self._u(-0.04, 0.04), self._u(0.05, 0.1)]))
        yield from self._pause()
        yield from self._open_or_close()

    # ----- the plan --------------------------------------------------------------------------------------
    def _surface_z(self, target: str | None) -> float:
        if target == "ink_pad":
            return 2 * mdl.INK_PAD_HALF[2]
        if target in ("paper", "glue_area"):
            return 2 * mdl.AREA_HALF[2]
        if target == "part":
            return 2 * mdl.OBJECTS["part"].parts[0].half[2] + self._surface_under("part")
        return 0.0

    def _surface_under(self, name: str) -> float:
        return float(self.obs.objects[name][2]) if name in self.obs.objects else 0.0

    def _where(self, step: Step) -> np.ndarray:
        if step.at is not None:
            return np.array(step.at[:2], float)
        if step.target in self.layout.fixtures:
            return np.array(self.layout.fixtures[step.target][:2], float)
        if step.target in self.layout.objects:
            return self.obs.objects[step.target][:2].copy()
        raise ValueError(f"step {step} has no place to act")

    def _run(self) -> Script:
        self._holding = self.layout.held
        demonstrates = any(step.skill != CALIBRATION_POSE for step in self.plan)
        yield from self._wait(self._u(0.2, 0.5))
        if demonstrates:
            yield from self._pedal("teach")
        yield from self._pause()
        for step in self.plan:
            yield from self._do(step)
            yield from self._pause()
        yield from self._transit(np.array([*mdl.HOME_P[:2], mdl.HOME_P[2]]), tool_quat(0.0))
        yield from self._pause()
        if demonstrates:
            yield from self._pedal("teach")
        yield from self._wait(0.2)

    def _do(self, step: Step) -> Script:
        s = step.skill
        jitter = self.rng.normal(0, 0.008, 2)
        if s == skills.PICK:
            yield from self._pick(step.target)
        elif s == skills.PLACE:
            if step.at is None:  # release where the object is (e.g. the peg in its hole)
                yield from self._wait(self._u(0.2, 0.5))
                self._let_go()
                yield from self._open_or_close()
                self._holding = None
                yield from self._move(self.p + np.array([0, 0, self._u(0.05, 0.08)]), speed=self._u(0.06, 0.15),
                                      hesitate=False)
            else:
                surface = self._surface_z(step.extra.get("on"))
                yield from self._place(self._holding, step.at, surface, step.forceful)
        elif s in (skills.CLOSE_GRIPPER, skills.OPEN_GRIPPER):
            yield from self._gripper_in_air()
        elif s == skills.PRESS:
            to = step.extra.get("slide_to")
            yield from self._press(self._where(step) + jitter, self._surface_z(step.target), step.then_slide,
                                   None if to is None else np.array(to, float), step.extra.get("force"))
        elif s == skills.SLIDE:
            yield from self._slide(self._where(step) + jitter, self._surface_z(step.target),
                                   np.array(step.extra["to"], float))
        elif s == skills.CONTOUR:
            yield from self._contour(np.array(self.layout.fixtures["disc"][:2]), mdl.DISC_RADIUS)
        elif s == skills.PEG_IN_HOLE:
            yield from self._peg_in_hole(self.layout.fixtures["hole_block"])
        elif s == skills.USER:
            yield from self._user()
        elif s == CALIBRATION_POSE:
            yield from self._calibration_pose(step)
        else:
            raise ValueError(f"the teacher cannot perform {s!r}")
