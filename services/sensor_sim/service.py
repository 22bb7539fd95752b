"""`intap sim`: the simulated teaching cell as a live Zenoh service (thin wiring around `CellRunner`).

Steps the physics in (a multiple of) real time on the service's tick, publishes what the runner
produces (`robot/*`, `teach/*`, `sim/truth`), executes `robot/cmd` impedance targets within the robot's own
limits (docs/robot-side-limits.md: refusals and clamps in the health counters), takes pedal presses
from people (`teach/pedal`), and answers `sim/teacher` by letting the simulated person demonstrate a
scenario — the reply comes when the demonstration is over (`calibrate`: the tool calibration motion, no
demonstration; a `tool` parameter names the tool of the new cell). With `--no-tool-info` the cell does
not announce its tool on `robot/tool` (as most real robots: the tool estimator finds it from the wrench).
It follows `executor/status`: while the executor waits in a User Interaction hand-over the teach pedal is the
person's "done" (it starts no recording), and with `--takes-hand` the simulated person takes the hand.
"""

from __future__ import annotations

import argparse
import re
import secrets
import time
from dataclasses import asdict, fields, replace
from typing import Any

import numpy as np

from services.sensor_sim import model as mdl
from services.sensor_sim.cell import DEFAULT_CONFIG
from services.sensor_sim.runner import CellRunner
from services.sensor_sim.scenarios import CALIBRATE, SCENARIOS
from services.sensor_sim.teacher import TICK, TeacherKnobs
from shared import keys
from shared.service import QueryError, Responder, Service
from shared.session import SessionSettings, settings_from_args

#: robot streams go out with congestion control DROP: a slow subscriber never stalls the robot
STREAMS = {keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER}
#: never step more than this much sim time in one tick, nor more than CATCH_UP_TICKS ticks' worth: after a
#: stall the clock jumps instead (the cell slows down, it never computes ahead blind: commands that arrive
#: meanwhile would act late; 0.25 s computed at once after a stall pulled the tool 6 cm behind an executor's
#: targets and read 22 N in free motion)
MAX_CATCH_UP_S = 0.04
CATCH_UP_TICKS = 2.5
TOOL_EVERY_S = 1.0


#: cells one `intap sim --cells N` process may simulate
MAX_CELLS = 64


def cell_namespaces(first: str, n: int) -> list[str]:
    """The namespaces of n cells from `first`: its trailing number counts up (intap/cell0 -> intap/cell0,
    intap/cell1, ...); without one, 0, 1, ... are appended (lab/robot -> lab/robot0, lab/robot1, ...)."""
    m = re.search(r"\d+$", first)
    if m is None:
        return [first] if n == 1 else [f"{first}{i}" for i in range(n)]
    stem, digits = first[:m.start()], m.group()
    return [f"{stem}{int(digits) + i:0{len(digits)}d}" for i in range(n)]


class SimService(Service):
    name = "sim"
    #: the simulated person's control period (`teacher.TICK`): the cell computes 20 ms at a time and applies the
    #: `robot/cmd` that came meanwhile at each tick. A shorter tick pays a wake-up with cold caches for less
    #: work each time, which costs more CPU than the work itself (figures: docs/performance.md, "Load")
    tick_period = TICK

    def __init__(self, settings: SessionSettings | None = None, speed: float = 1.0, seed: int = 0,
                 tool_info: bool = True, takes_hand: bool = False) -> None:
        super().__init__(settings)
        self.tool_info = tool_info
        self.takes_hand = takes_hand
        if not speed > 0:
            raise ValueError(f"--speed must be > 0, got {speed}")
        self.speed = speed
        self.seed = seed
        self.runner: CellRunner | None = None
        self._teacher_reply: Responder | None = None
        self._demo_start = 0.0
        self._truth: list[dict[str, Any]] = []
        # a command's latency is wall time: at `speed` x real time it takes `speed` x as much robot time
        self.config = replace(DEFAULT_CONFIG, limits=DEFAULT_CONFIG.limits.scaled_for(speed))
        self._cmd_age = (0.0, 0.0)  # s of robot time: (the age of the latest robot/cmd followed, the largest)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--speed", type=float, default=1.0, help="sim time per wall time (default 1)")
        parser.add_argument("--seed", type=int, default=0, help="seed of the idle cell's layout and noise")
        parser.add_argument("--no-tool-info", action="store_true",
                            help="do not announce the tool on robot/tool (the tool estimator finds it)")
        parser.add_argument("--cells", type=int, default=1, metavar="N",
                            help="simulate N cells in this one process, namespaces counting up from --namespace's "
                                 "(intap/cell0: intap/cell0 .. cell<N-1>), seeds from --seed (default 1)")
        parser.add_argument("--takes-hand", action="store_true",
                            help="the simulated person takes the executor's User Interaction hand-overs: pushes "
                                 "the tool a few cm, then presses the teach pedal (default: waits for a real "
                                 "person's pedal or the page's CONTINUE)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SimService:
        return cls(settings_from_args(args), speed=args.speed, seed=args.seed, tool_info=not args.no_tool_info,
                   takes_hand=args.takes_hand)

    @classmethod
    def instances_from_args(cls, args: argparse.Namespace) -> list[Service]:
        """`--cells N`: N cells served by one loop (`serve_together`: one wake-up a tick for all of them)."""
        if not 1 <= args.cells <= MAX_CELLS:
            raise ValueError(f"--cells must be between 1 and {MAX_CELLS}, got {args.cells}")
        if args.cells == 1:
            return [cls.from_args(args)]
        base = settings_from_args(args)
        names = cell_namespaces(base.resolved().namespace or keys.DEFAULT_NAMESPACE, args.cells)
        return [cls(replace(base, namespace=ns), speed=args.speed, seed=args.seed + i, tool_info=not args.no_tool_info,
                    takes_hand=args.takes_hand) for i, ns in enumerate(names)]

    def setup(self) -> None:
        self.runner = CellRunner(self.config, seed=self.seed, run_id=secrets.token_hex(3), counters=self.counters)
        self.runner.takes_hand = self.takes_hand
        self._wall0, self._sim0 = time.monotonic(), self.runner.t
        self._last_tool_t = -1e9
        self.subscribe(keys.ROBOT_CMD, self._on_cmd)
        self.subscribe(keys.TEACH_PEDAL, self._on_pedal, remote_only=True)
        self.subscribe(keys.EXECUTOR_STATUS, self._on_executor)
        self.queryable(keys.SIM_TEACHER, self._on_teacher, deferred=True, acts=True)

    def health_details(self) -> dict[str, Any]:
        r = self.runner
        return {"sim_time": r.t if r else 0.0, "speed": self.speed, "recording": bool(r and r.recording),
                "demo_id": r.demo_id if r else "", "teaching": self._teacher_reply is not None,
                "cmd_limits": asdict(self.config.limits), "cmd_age_s": {"last": self._cmd_age[0],
                                                                        "max": self._cmd_age[1]},
                "last_refusal": r.last_refusal if r else "", "takes_hand": self.takes_hand,
                "handover_waiting": bool(r and r.handover_waiting),
                # what `sim/teacher` demonstrates: the page lists these (it asks here, it does not import the sim)
                "scenarios": [{"name": s.name, "description": s.description} for s in SCENARIOS.values()]}

    # ---- inputs ----------------------------------------------------------------------------------------
    def _on_cmd(self, msg: dict[str, Any]) -> None:
        msg.pop("_key", None)
        try:
            self.runner.apply_cmd(msg)
        except ValueError:
            return  # refused: counted (refused.robot/cmd.<reason>) and logged by the runner; the robot holds
        age = round(self.runner.t - msg["t"], 6)
        self._cmd_age = (age, max(age, self._cmd_age[1]))

    def _on_executor(self, msg: dict[str, Any]) -> None:
        """The executor's hand-over (state `waiting`): the teach pedal means "done" meanwhile, and the simulated
        person may take the hand (`--takes-hand`)."""
        self.runner.set_handover(msg["state"] == "waiting")

    def _on_pedal(self, msg: dict[str, Any]) -> None:
        self._publish_all(self.runner.press_pedal(msg["pedal"]))

    def _on_teacher(self, args: dict[str, Any], key: str, responder: Responder) -> None:
        if self._teacher_reply is not None:
            raise QueryError("busy", f"the simulated person is already demonstrating ({self.runner.demo_id})")
        scenario = args.pop("scenario", None)
        if not isinstance(scenario, str) or (scenario not in SCENARIOS and scenario != CALIBRATE.name):
            raise QueryError("unknown_scenario", f"unknown scenario {scenario!r}; expected one of: "
                             f"{', '.join([*SCENARIOS, CALIBRATE.name])}")
        seed = args.pop("seed", 0)
        teacher = args.pop("teacher", None)
        tool = args.pop("tool", None)
        names = [f.name for f in fields(TeacherKnobs)]
        unknown = sorted(set(args) - set(names))
        if unknown:
            raise QueryError("bad_request",
                             f"unknown teacher knob(s) {', '.join(unknown)}; expected: {', '.join(names)}")
        try:
            knobs = TeacherKnobs(**args) if args else None
            if scenario == CALIBRATE.name:
                rng = np.random.default_rng([seed, len(SCENARIOS)])
                layout, plan = CALIBRATE.build(rng)
                info = self.runner.start_plan(plan, layout, seed, knobs, teacher, CALIBRATE.name, rng, tool)
            else:
                info = self.runner.start_demo(scenario, seed, knobs, teacher, tool)
        except (ValueError, TypeError) as e:
            raise QueryError("bad_request", str(e)) from None
        self._teacher_reply = responder
        self._demo_start = self.runner.t
        self._truth = []
        self.log.info("demonstrating %s (%s, tool %s)", scenario, info.teacher, info.tool)

    # ---- stepping --------------------------------------------------------------------------------------
    def on_tick(self) -> None:
        self.drain()  # apply the commands that arrived before stepping
        r = self.runner
        n = int(self.sim_time_due(time.monotonic(), r.t) / mdl.TIMESTEP)
        if n <= 0:
            return
        self._publish_all(r.step(n))
        if self.tool_info and r.t - self._last_tool_t >= TOOL_EVERY_S and r.cell.tool:
            self._last_tool_t = r.t
            self.publish(keys.ROBOT_TOOL, {**r.cell.tool, "t": r.t})
        if self._teacher_reply is not None and r.demo_done:
            reply, self._teacher_reply = self._teacher_reply, None
            reply.reply({"demo_id": r.demo_id, "duration_s": r.t - self._demo_start, "truth": self._truth,
                         "scenario": r.info.scenario if r.info else ""})

    def sim_time_due(self, now: float, t: float) -> float:
        """The sim time to step now (monotonic `now`, sim time `t`) to keep `speed` x real time.

        Behind by more than 2.5 ticks' worth (>= `MAX_CATCH_UP_S`) after a stall or on a slow machine, the
        cell steps only that much and forgets the rest (counted in `clock_jumps`): from there it keeps real
        time again, later than the wall clock by what it forgot.
        """
        lag = self._sim0 + (now - self._wall0) * self.speed - t
        most = max(MAX_CATCH_UP_S, CATCH_UP_TICKS * self.tick_period * self.speed)
        if lag > most:
            self.counters["clock_jumps"] += 1
            self._sim0 -= lag - most  # the reference moves back: what was not computed is forgotten
            lag = most
        return lag

    def _publish_all(self, messages: list[tuple[str, dict[str, Any]]]) -> None:
        for key, msg in messages:
            if key == keys.ROBOT_TOOL and not self.tool_info:
                continue
            if key == keys.SIM_TRUTH:
                self._truth.append(msg)
            self.publish(key, msg, drop=key in STREAMS)

    def teardown(self) -> None:
        if self._teacher_reply is not None:
            self._teacher_reply.fail("stopped", "the simulator stopped during the demonstration")
        if self.runner is not None:
            self.runner.cell.disconnect()
