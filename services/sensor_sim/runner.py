"""`CellRunner`: the one stepping loop of the simulator, used by the live service and by offline generation.

It owns a `Cell` and, during a demonstration, a `Teacher`; `step(n)` advances the physics by n steps of
2 ms and returns the contract messages to publish, in time order: `robot/ft` (500 Hz), `robot/pose`
(250 Hz), `robot/gripper` (100 Hz), `robot/tool` (on change), `teach/pedal`, `teach/state` (on change and
at 1 Hz), `sim/truth` (when a skill ends). Every payload passes `shared.schema.validate`. `apply_cmd` executes a
`robot/cmd` within the robot's limits (`limits`; refused and clamped ones are counted in `counters`); the
commands applied before a `step(n)` act over all of its n steps, the control period.

Ground truth (`TruthTracker`) is decided physically: a gripper skill spans the fingers' motion (status 0);
a contact skill starts at the first contact between robot and environment, dated to the physics step
where MuJoCo's contact count rose (or the first touch of the person's hand on the gripper for User),
and ends when the contact ends (gaps under `CONTACT_GAP` are bounces), or, when the contact stays (a peg
left in its hole, an object pushed onto the table), where the gripper starts to open; everything else is Move.

In an execution, a User Interaction is the executor's hand-over (its status says `waiting`; the service
passes that on, `set_handover`): the teach pedal then means "done", not "record" (a press starts no
recording), and with `takes_hand` the simulated person takes the hand (`teacher.HandTaker`: pushes the tool
some centimetres, presses the teach pedal, lets go).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.sensor_sim import model as mdl
from services.sensor_sim.cell import DEFAULT_CONFIG, SPEED_CLAMPS, Cell, CellConfig, Samples
from services.sensor_sim.scenarios import SCENARIOS
from services.sensor_sim.scenarios import scenario as get_scenario
from services.sensor_sim.teacher import PROFILES, TICK, HandTaker, Observation, Step, Teacher, TeacherKnobs, profile
from shared import keys
from shared import skills as sk
from shared.robot import CommandRefused, parse_cmd
from shared.robot_limits import ThrottledLog

log = logging.getLogger(__name__)

Message = tuple[str, dict[str, Any]]
STEPS_PER_TICK = round(TICK / mdl.TIMESTEP)  # 10
POSE_EVERY = 2  # 250 Hz
GRIPPER_EVERY = 5  # 100 Hz
STATE_EVERY = 500  # 1 Hz
#: a contact must be gone this long before a contact skill is over (bounces at impact do not end it)
CONTACT_GAP = 0.15


@dataclass
class DemoInfo:
    """What a demonstration was: scenario, seed, who, with what, where."""

    demo_id: str
    scenario: str
    seed: int
    teacher: str
    knobs: dict[str, float]
    tool: str
    layout: dict[str, Any]


class TruthTracker:
    """Turns the physical state at each tick into contiguous ground-truth skill segments."""

    def __init__(self, t0: float, status: int) -> None:
        self.label = sk.MOVE
        self.start = t0
        self._prev_status = status
        self._holding_before = status == 1
        self._gap_since: float | None = None
        self._seq = -1
        self._ended_seq = -1
        self.done: list[dict[str, Any]] = []

    def update(self, t: float, status: int, in_contact: bool, intent: str | None, intent_seq: int,
               pushing: bool, gripper_cmd: str, onset: float | None = None) -> list[dict[str, Any]]:
        """Feed one tick; returns the segments that ended now.

        `intent`/`intent_seq`: the contact skill the person is doing and its number; a skill whose contact
        has ended is not resumed by a touch under the same number (e.g. while lifting off). `onset`: the
        time of the physics step since the last tick at which a new contact appeared, if any; a contact
        skill that starts now starts there (the impact's first milliseconds belong to it, not to the Move)."""
        out: list[dict[str, Any]] = []
        if intent_seq == self._ended_seq:
            intent = None
        self._seq = intent_seq
        if status == 0 and self._prev_status != 0:
            self._holding_before = self._prev_status == 1
        if self._prev_status == 0 and status != 0:
            if gripper_cmd == "close":
                label = sk.PICK if status == 1 else sk.CLOSE_GRIPPER
            else:
                label = sk.PLACE if self._holding_before else sk.OPEN_GRIPPER
            self.label = label  # the gripper segment gets its name when the fingers stop
            out += self._switch(t, sk.MOVE)
        self._prev_status = status
        if status == 0:
            if self.label != "gripper":
                out += self._switch(t, "gripper")
            return out
        want = sk.MOVE
        if pushing or (intent == sk.USER and self.label == sk.USER):
            want = sk.USER
        elif intent == sk.PEG_IN_HOLE and self.label == sk.PEG_IN_HOLE:
            want = intent  # the peg may hang free in the hole for a moment: still being inserted
        elif in_contact and intent in sk.CONTACT_SKILLS:
            want = intent
        elif in_contact and self.label in sk.CONTACT_SKILLS and intent is None:
            want = self.label  # pushing is over but the contact stays (a peg in its hole): until the gripper acts
        if want == self.label:
            self._gap_since = None
            return out
        if want == sk.MOVE and self.label in sk.CONTACT_SKILLS and not pushing:
            # debounce: a contact skill ends where the contact ended, once that lasted CONTACT_GAP
            if self._gap_since is None:
                self._gap_since = t
            if t - self._gap_since < CONTACT_GAP - 1e-9:
                return out
            end, self._gap_since = self._gap_since, None
            self._ended_seq = self._seq
            return out + self._switch(end, sk.MOVE)
        self._gap_since = None
        if (onset is not None and want in sk.CONTACT_SKILLS and want != sk.USER and self.label == sk.MOVE
                and self.start < onset < t):
            t = onset
        return out + self._switch(t, want)

    def _switch(self, t: float, label: str) -> list[dict[str, Any]]:
        seg = []
        if t > self.start and self.label != "gripper":
            seg = [{"label": self.label, "t_start": float(self.start), "t_end": float(t)}]
        self.label, self.start = label, t
        self.done += seg
        return seg

    def close(self, t: float) -> list[dict[str, Any]]:
        """End the recording: the running segment ends at t."""
        label = self.label if self.label != "gripper" else sk.MOVE
        if t <= self.start:
            return []
        seg = [{"label": label, "t_start": float(self.start), "t_end": float(t)}]
        self.done += seg
        self.label, self.start = sk.MOVE, t
        return seg


class StreamArrays:
    """The robot streams (`robot/ft`, `robot/pose`, `robot/gripper`) as arrays, for offline generation.

    A runner made with `streams_as_arrays=True` puts each sample here instead of into a message: the same
    samples at the same rates (pose every `POSE_EVERY`, gripper every `GRIPPER_EVERY` physics steps), minus
    the cost of one dict per sample. `shared.recording.Recording` takes them as they are.
    """

    def __init__(self) -> None:
        self._ft_t: list[np.ndarray] = []
        self._ft: list[np.ndarray] = []
        self._pose_t: list[np.ndarray] = []
        self._pose: list[np.ndarray] = []
        self._grip_t: list[np.ndarray] = []
        self._grip: list[np.ndarray] = []

    def add(self, s: Samples, j: np.ndarray, status: int) -> None:
        """Samples of physics steps number `j` (1-based), with the gripper status at their end."""
        self._ft_t.append(s.t)
        self._ft.append(s.ft)
        k = j % POSE_EVERY == 0
        self._pose_t.append(s.t[k])
        self._pose.append(s.pose[k])
        k = j % GRIPPER_EVERY == 0
        self._grip_t.append(s.t[k])
        self._grip.append(np.column_stack([s.width[k], np.full(int(k.sum()), float(status))]))

    def arrays(self, t0: float, t1: float) -> dict[str, np.ndarray]:
        """`{ft_t, ft, pose_t, pose, grip_t, grip}` of the samples with t0 <= t <= t1."""
        out: dict[str, np.ndarray] = {}
        for name, width in (("ft", 6), ("pose", 7), ("grip", 2)):
            times = getattr(self, f"_{name}_t")
            t = np.concatenate(times) if times else np.empty(0)
            v = np.concatenate(getattr(self, f"_{name}")) if times else np.empty((0, width))
            keep = (t >= t0) & (t <= t1)
            out[f"{name}_t"], out[name] = t[keep], v[keep]
        return out


class CellRunner:
    """The simulator's loop: a cell, optionally a teacher demonstrating, and the messages they produce."""

    def __init__(self, config: CellConfig = DEFAULT_CONFIG, seed: int = 0, streams_as_arrays: bool = False,
                 run_id: str = "", counters: Counter[str] | None = None) -> None:
        self.config = config
        #: `robot/cmd` refused (`refused.robot/cmd.<reason>`) and clamped (`clamped.robot/cmd.speed`), over all
        #: the cells of this runner (the live service passes its health counters)
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.last_refusal = ""
        self._limit_log = ThrottledLog(log)
        self._clamps_logged = self.counters[SPEED_CLAMPS]
        #: with `streams_as_arrays`, the robot streams go here instead of into `step`'s messages
        self.streams: StreamArrays | None = StreamArrays() if streams_as_arrays else None
        self.cell = Cell(mdl.Layout(), mdl.TOOLS[0], seed=seed, config=config, counters=self.counters)
        self.cell.connect()
        self.teacher: Teacher | None = None
        self.info: DemoInfo | None = None
        self.recording = False
        self._t_start: float | None = None  # robot time the latest demonstration began
        self.demo_id = ""
        self.demo_done = False
        self._truth: TruthTracker | None = None
        self._steps = 0
        self._last_tool: dict[str, Any] | None = None
        self._pending: list[Message] = []
        self._demos = 0
        # `run_id` (the live service: random per process) keeps ids unique across restarts of the sim (the store
        # ignores a demo_id it has stored before); recordings made from a seed stay reproducible without it
        self._suffix = f"-{run_id}" if run_id else ""
        self._demo_id_spent = False  # the current demo_id's recording has ended
        self._ncon_t: list[tuple[np.ndarray, np.ndarray]] = []  # (t, ncon) of the physics steps since the last tick
        self._ncon_before = 0
        #: the simulated person takes the executor's hand-overs (User Interaction) when it waits for them
        self.takes_hand = False
        self.handover_waiting = False  # the executor waits in a hand-over: the teach pedal means "done"
        self._hand: HandTaker | None = None
        self._hand_rng = np.random.default_rng([seed, 21])

    # ----- control -----------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.cell.t

    def start_demo(self, scenario: str, seed: int = 0, knobs: TeacherKnobs | None = None,
                   teacher: str | None = None, tool: str | None = None) -> DemoInfo:
        """Build a randomised cell for `scenario` and let a simulated person demonstrate it.

        The person is `teacher` (a profile name), else drawn from the profiles; `knobs` override the
        profile's. Layout, tool and friction are drawn from `seed` (`tool`, a name of `model.TOOLS` or
        `model.UNSEEN_TOOLS`, overrides the draw); the clock continues.
        """
        sc = get_scenario(scenario)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
        rng = np.random.default_rng([seed, list(SCENARIOS).index(scenario)])
        layout, plan = sc.build(rng)
        return self.start_plan(plan, layout, seed, knobs, teacher, scenario, rng, tool)

    def start_plan(self, plan: list[Step], layout: mdl.Layout, seed: int = 0, knobs: TeacherKnobs | None = None,
                   teacher: str | None = None, name: str = "custom",
                   rng: np.random.Generator | None = None, tool: str | None = None) -> DemoInfo:
        """Like `start_demo`, for a plan and layout of your own (e.g. one skill under test)."""
        rng = np.random.default_rng(seed) if rng is None else rng
        drawn = mdl.TOOLS[int(rng.integers(len(mdl.TOOLS)))]  # drawn always: the rest of the draw stays put
        tool_spec = drawn if tool is None else mdl.tool_spec(tool)
        who = PROFILES[int(rng.integers(len(PROFILES)))] if teacher is None else profile(teacher)
        k = knobs if knobs is not None else who.knobs
        scenario = name
        if self.recording:
            self._pending += self._set_recording(False)
        self.cell = Cell(layout, tool_spec, seed=int(rng.integers(2**31)), config=self.config, t0=self.t,
                         counters=self.counters)
        self.cell.connect()
        self._ncon_t, self._ncon_before = [], int(self.cell.d.ncon)
        self._last_tool = None
        self.teacher = Teacher(plan, layout, k, rng, self.cell.tcp_pose())
        self._demos += 1
        self.demo_id = f"sim-{scenario}-{seed}-{self._demos}{self._suffix}"
        self._demo_id_spent = False
        self.demo_done = False
        self.info = DemoInfo(self.demo_id, scenario, seed, who.name if knobs is None else f"{who.name}+knobs",
                             k.as_dict(), tool_spec.name, layout.as_dict())
        log.info("demonstration %s: %s by %s with %s", self.demo_id, scenario, self.info.teacher, tool_spec.name)
        return self.info

    def apply_cmd(self, msg: Mapping[str, Any]) -> None:
        """Execute a `robot/cmd` payload within the robot's limits; raises `CommandRefused` (a ValueError)
        otherwise, counted and logged (at most once a second per reason), the robot's state unchanged."""
        try:
            cmd = parse_cmd(msg)
            if self.teacher is not None and not self.teacher.done:
                raise CommandRefused("teaching", "robot/cmd refused: the simulated teacher is guiding the robot")
            self.cell.send(cmd)
        except CommandRefused as e:
            self.counters[f"refused.robot/cmd.{e.reason}"] += 1
            self.last_refusal = str(e)
            self._limit_log.warning(f"refused {e.reason}", str(e))
            raise

    def press_pedal(self, pedal: str) -> list[Message]:
        """A pedal pressed by a real person (`intap teach start|stop`); returns the messages it causes."""
        if pedal not in ("teach", "gripper"):
            raise ValueError(f"unknown pedal {pedal!r}; expected 'teach' or 'gripper'")
        msgs = self._pedal(pedal)
        self._pending += msgs
        return msgs

    def set_handover(self, waiting: bool) -> None:
        """The executor waits in a hand-over (True) or not any more: with `takes_hand` the simulated person
        takes the hand when it begins, and lets go without pressing when it ends before they pressed."""
        if waiting and not self.handover_waiting and self.takes_hand and self._hand is None and (
                self.teacher is None or self.teacher.done):
            self._hand = HandTaker.draw(self.t, self._hand_rng)
            self.counters["handover.taken"] += 1
            log.info("the simulated person takes the hand-over: pushes %.1f N toward %s, then the teach pedal",
                     self._hand.force, np.round(self._hand.direction, 2).tolist())
        if not waiting and self._hand is not None and not self._hand.pressed:
            self._hand.cancel(self.t)
        self.handover_waiting = waiting

    def reset_objects(self) -> None:
        """Put the objects back where the demonstration found them (to execute the taught task)."""
        self.cell.reset_objects()

    # ----- stepping ------------------------------------------------------------------------------------------
    def step(self, n: int) -> list[Message]:
        """Advance n physics steps (2 ms each); the messages produced, in time order."""
        out, self._pending = self._pending, []
        self.cell.follow_for(n)  # the commands applied before this step act over all of it
        remaining = n
        while remaining > 0:
            k = min(remaining, STEPS_PER_TICK - self._steps % STEPS_PER_TICK)
            samples = self.cell.step(k)
            self._ncon_t.append((samples.t, samples.ncon))
            self._emit_samples(samples, out)
            remaining -= k
            if self._steps % STEPS_PER_TICK == 0:
                self._tick(out)
        if self.counters[SPEED_CLAMPS] > self._clamps_logged:
            self._clamps_logged = self.counters[SPEED_CLAMPS]
            self._limit_log.warning("clamped speed", f"robot/cmd: a target followed at the speed limits "
                                    f"({self.config.limits.max_speed:g} m/s, {self.config.limits.max_angular_speed:g} "
                                    f"rad/s), slower than sent ({self._clamps_logged} commands in all)")
        return out

    def run_demo(self) -> list[Message]:
        """Step until the current demonstration is over; all its messages."""
        out: list[Message] = []
        limit = self._steps + int(600 / mdl.TIMESTEP)
        while not self.demo_done:
            if self._steps > limit:
                raise RuntimeError(f"demonstration {self.demo_id} did not finish within 600 s of sim time")
            out += self.step(STEPS_PER_TICK * 50)
        return out

    # ----- internals -----------------------------------------------------------------------------------------
    def _teach_state(self, t: float) -> dict[str, Any]:
        """`teach/state` at robot time `t`; `t_start` lets a service that hears of the demonstration late (a
        restart) know what it missed."""
        msg: dict[str, Any] = {"t": t, "recording": self.recording, "demo_id": self.demo_id}
        return {**msg, "t_start": self._t_start} if self.recording and self._t_start is not None else msg

    def _emit_samples(self, s: Samples, out: list[Message]) -> None:
        n = len(s.t)
        j = np.arange(self._steps + 1, self._steps + n + 1)
        status = self.cell.status
        if self.streams is not None:
            self.streams.add(s, j, status)
            if self.demo_id:
                for i in np.flatnonzero(j % STATE_EVERY == 0).tolist():
                    out.append((keys.TEACH_STATE, self._teach_state(float(s.t[i]))))
        else:
            t = s.t.tolist()
            f, tau = s.ft[:, :3].tolist(), s.ft[:, 3:].tolist()
            p, q = s.pose[:, :3].tolist(), s.pose[:, 3:].tolist()
            width = s.width.tolist()
            ft_key, pose_key, grip_key = keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER
            for i, ji in enumerate(j.tolist()):
                ti = t[i]
                out.append((ft_key, {"t": ti, "f": f[i], "tau": tau[i]}))
                if ji % POSE_EVERY == 0:
                    out.append((pose_key, {"t": ti, "p": p[i], "q": q[i]}))
                if ji % GRIPPER_EVERY == 0:
                    out.append((grip_key, {"t": ti, "width": width[i], "status": status}))
                if ji % STATE_EVERY == 0 and self.demo_id:
                    out.append((keys.TEACH_STATE, self._teach_state(ti)))
        self._steps += n
        tool = self.cell.tool
        if tool is not self._last_tool and tool != self._last_tool:
            self._last_tool = tool
            out.append((keys.ROBOT_TOOL, {**tool, "t": float(s.t[-1])}))

    def _contact_onset(self) -> float | None:
        """The first physics step since the last tick with more contacts than before it (None: none)."""
        chunks, self._ncon_t = self._ncon_t, []
        before = self._ncon_before
        if not chunks:
            return None
        self._ncon_before = int(chunks[-1][1][-1])
        for t, ncon in chunks:
            rose = np.flatnonzero(ncon > before)
            if rose.size:
                return float(t[rose[0]])
        return None

    def _tick(self, out: list[Message]) -> None:
        cell = self.cell
        teacher = self.teacher
        onset = self._contact_onset()
        if teacher is None or teacher.done:
            self._take_hand(out)
            return
        pose = cell.tcp_pose()
        contact = cell.contact_wrench()
        in_contact = cell.in_contact()
        obs = Observation(t=cell.t, pose=pose, contact=contact, in_contact=in_contact, status=cell.status,
                          width=cell.width, objects={n: cell.object_pose(n) for n in cell.layout.objects})
        act = teacher.act(obs)
        cell.set_target(act.p, act.q, act.wrench, act.stiffness)
        cell.push_gripper(act.push)
        if self._truth is not None:
            out += [(keys.SIM_TRUTH, seg) for seg in self._truth.update(
                cell.t, cell.status, in_contact, act.intent, act.intent_seq, act.push is not None,
                cell.gripper_command, onset if in_contact else None)]
        for pedal in act.pedals:
            out += self._pedal(pedal)
        if teacher.done and not self.recording:
            self.demo_done = True

    def _take_hand(self, out: list[Message]) -> None:
        hand = self._hand
        if hand is None:
            return
        t = self.cell.t
        push, pedal = hand.act(t)
        self.cell.push_gripper(push)
        if pedal:
            out += self._pedal("teach")
        if hand.done(t):
            self.cell.push_gripper(None)
            self._hand = None

    def _pedal(self, pedal: str) -> list[Message]:
        t = self.cell.t
        msgs: list[Message] = [(keys.TEACH_PEDAL, {"t": t, "pedal": pedal})]
        if pedal == "teach" and self.handover_waiting and not self.recording:
            self.counters["handover.pedal"] += 1  # the person's "done" to the executor: no recording begins
        elif pedal == "teach":
            msgs += self._set_recording(not self.recording)
        else:
            self.cell.toggle_gripper()
        return msgs

    def _set_recording(self, on: bool) -> list[Message]:
        t = self.cell.t
        msgs: list[Message] = []
        if on:
            if not self.demo_id or self._demo_id_spent:  # every recording is a demonstration of its own
                self._demos += 1
                self.demo_id = f"live-{self._demos}{self._suffix}"
            self._demo_id_spent = False
            self._t_start = t
            self._truth = TruthTracker(t, self.cell.status) if self.teacher is not None else None
        elif self._truth is not None:
            msgs += [(keys.SIM_TRUTH, seg) for seg in self._truth.close(t)]
            self._truth = None
        self.recording = on
        self._demo_id_spent = self._demo_id_spent or not on
        msgs.append((keys.TEACH_STATE, self._teach_state(t)))
        if on and self._last_tool is not None:
            msgs.append((keys.ROBOT_TOOL, {**self._last_tool, "t": t}))
        return msgs

