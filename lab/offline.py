"""Learning and executing a task graph directly on a simulated cell (`CellRunner`), without Zenoh.

The same planning and command loop as the live service (`plan`, `execution`), stepping the runner by one
control period per command. Used by the tests and for the round-trip numbers: replay the demonstration,
learn from demonstration and replay together (thesis section 4.1), put the objects back, execute.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.executor.execution import Execution, RobotState
from services.executor.learning import LearnedSkill, demos_from_samples, learn_skill, pushed_as_shown, skill_kind
from services.executor.plan import RATE_HZ, SkillPlan, plan_demo, plan_graph, plan_skill
from services.executor.safety import Limits
from services.graph_store.samples import slice_samples
from services.sensor_sim import model as mdl
from services.sensor_sim.runner import CellRunner, Message
from shared import keys
from shared.recording import Recording

log = logging.getLogger(__name__)

CONTROL_STEPS = round(1.0 / (RATE_HZ * mdl.TIMESTEP))  # physics steps per command (100 Hz: 5)
#: an execution that has not finished after its plans' duration plus this is cut off (s of sim time)
OVERTIME_S = 30.0


@dataclass
class TaughtSkill:
    """One skill of a graph as the executor receives it: graph index, label and its sample sets."""

    index: int
    label: str
    samples: list[Recording]


def run_on_runner(runner: CellRunner, execution: Execution,
                  on_tick: Callable[[CellRunner], None] | None = None) -> list[Message]:
    """Drive the cell with `execution` until it finishes; every message of the run (robot streams,
    robot/cmd, executor/status) in time order. `on_tick(runner)` is called after each control period."""
    state = RobotState()
    # the tool in use is announced first, as a live cell does for late joiners (a recording needs it)
    out: list[Message] = [(keys.ROBOT_TOOL, {**runner.cell.tool, "t": runner.t})]
    state.offer(*out[0])
    for key, msg in runner.step(CONTROL_STEPS):
        state.offer(key, msg)
        out.append((key, msg))
    limit = runner.t + sum(p.duration for p in execution.plans) + OVERTIME_S
    while True:
        obs = state.observation()
        cmd = execution.update(obs)
        for ev in execution.events:
            out.append((keys.EXECUTOR_STATUS, {"t": obs.t, **ev}))
        execution.events.clear()
        if cmd is not None:
            runner.apply_cmd(cmd)
            out.append((keys.ROBOT_CMD, cmd))
        if execution.finished:
            break
        if runner.t > limit:
            execution.fail(f"the execution did not finish within {OVERTIME_S:g} s of its plan", obs)
            continue
        for key, msg in runner.step(CONTROL_STEPS):
            state.offer(key, msg)
            out.append((key, msg))
        if on_tick is not None:
            on_tick(runner)
    return out


def start_pose(runner: CellRunner) -> np.ndarray:
    return runner.cell.tcp_pose()


def execute_plans(runner: CellRunner, plans: Sequence[tuple[int, str, SkillPlan]], limits: Limits,
                  on_tick: Callable[[CellRunner], None] | None = None) -> tuple[Execution, list[Message]]:
    """Chain and check the plans from the robot's pose, then run them; the execution and its messages."""
    execution = Execution(plan_graph(list(plans), start_pose(runner), limits), limits)
    return execution, run_on_runner(runner, execution, on_tick)


def learn_skills(skills: Sequence[TaughtSkill], replays: dict[int, Recording] | None = None,
                 seed: int = 0) -> dict[int, LearnedSkill]:
    """Learn each skill from all its sample sets and its replay, if any (a contact skill's replay pushing
    where the demonstrations did: `pushed_as_shown`)."""
    replays = replays or {}
    out = {}
    for s in skills:
        demos = [d for rec in s.samples for d in demos_from_samples(rec)]
        again = demos_from_samples(replays[s.index]) if s.index in replays else []
        if skill_kind(s.label) == "contact":
            again = [pushed_as_shown(r, demos) for r in again]
        out[s.index] = learn_skill(s.label, [*demos, *again], seed)
    return out


def replay(runner: CellRunner, skills: Sequence[TaughtSkill], limits: Limits) -> tuple[dict[int, Recording], Execution]:
    """Replay each skill's first demonstration on the cell; the robot's samples of each skill's span."""
    plans = [(s.index, s.label, plan_demo(s.index, s.label, demos_from_samples(s.samples[0])[0], limits))
             for s in skills]
    execution, messages = execute_plans(runner, plans, limits)
    rec = Recording.from_messages(messages)
    out = {}
    for span in execution.spans:
        if span.kind != "transition":
            out[span.skill_index] = slice_samples(rec, span.t_start, span.t_end)
    return out, execution


def learned_plans(learned: dict[int, LearnedSkill], limits: Limits,
                  from_index: int = 0) -> list[tuple[int, str, SkillPlan]]:
    """The plans of the learned skills from `from_index` on, in graph order."""
    return [(i, s.label, plan_skill(i, s, limits)) for i, s in sorted(learned.items()) if i >= from_index]
