"""The robot side's own limits on `robot/cmd` (docs/robot-side-limits.md), on the real MuJoCo cell: a raw
command far away, at full stiffness, pushing 150 N is refused on a live sim over real Zenoh; an attacker who
keeps within every per-command limit moves the tool no faster than the speed limit; a stale command, or one
stamped ahead of the robot's clock, is not followed; the executor's hold at the pose it saw is accepted; and
the executor's own replay, right after the simulated teacher handed over, is refused or slowed nowhere."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from lab.offline import TaughtSkill, replay
from services.executor.safety import Limits
from services.graph_store.samples import slice_samples
from services.sensor_sim.cell import SPEED_CLAMPS
from services.sensor_sim.runner import CellRunner
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.recording import Recording
from shared.robot import CommandRefused
from shared.robot_limits import DEFAULT_LIMITS
from shared.service import call
from shared.session import open_session
from tests.conftest import serving, wait_for

DOWN = [0.0, 1.0, 0.0, 0.0]
#: the attack of issue 16: a far corner of the workspace on the table, with the old maximum stiffness and push
FAR = np.array([0.85, 0.45, 0.0])


@pytest.fixture
def live_sim(zsettings):
    with serving(SimService(zsettings, speed=1.0)) as (svc,):
        yield svc


class Streams:
    """robot/pose and robot/ft as they arrive, as the attacker on the open router sees them."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.poses: list[dict[str, Any]] = []
        self.fts: list[dict[str, Any]] = []
        self._subs = [session.declare_subscriber(keys.ROBOT_POSE, lambda s: self.poses.append(
                          schema.decode(keys.ROBOT_POSE, s.payload.to_bytes()))),
                      session.declare_subscriber(keys.ROBOT_FT, lambda s: self.fts.append(
                          schema.decode(keys.ROBOT_FT, s.payload.to_bytes())))]
        wait_for(lambda: len(self.poses) > 10 and len(self.fts) > 10, 10, "the robot's streams")

    @property
    def t(self) -> float:
        """The robot time of the newest robot/ft: what a command's `t` must be."""
        return self.fts[-1]["t"]

    @property
    def p(self) -> np.ndarray:
        return np.array(self.poses[-1]["p"])

    def mark(self) -> tuple[int, int]:
        return len(self.poses), len(self.fts)

    def since(self, mark: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose times, positions and sensor force norms since `mark`."""
        poses, fts = self.poses[mark[0]:], self.fts[mark[1]:]
        return (np.array([m["t"] for m in poses]), np.array([m["p"] for m in poses]),
                np.linalg.norm(np.array([m["f"] for m in fts]), axis=1))

    def wait_robot_time(self, seconds: float) -> None:
        """Let the robot run `seconds` of its own time from now."""
        t0 = self.t
        wait_for(lambda: self.t >= t0 + seconds, 10 + 2 * seconds, f"{seconds} s of robot time")

    def send(self, cmd: dict[str, Any]) -> None:
        self.session.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, cmd))


def counters(session: Any) -> dict[str, int]:
    return call(session, keys.service_health("sim"))["counters"]


def refusals(session: Any) -> dict[str, int]:
    return {k: v for k, v in counters(session).items() if k.startswith("refused.")}


@pytest.mark.slow
def test_the_raw_cmd_attack_is_refused_and_one_within_every_command_limit_is_slowed(live_sim, zsettings):
    with open_session(zsettings) as s:
        robot = Streams(s)
        p0 = robot.p
        toward = (FAR - p0) / np.linalg.norm(FAR - p0)
        near = (p0 + 0.02 * toward).tolist()
        mark = robot.mark()
        robot.send({"t": robot.t, "p": FAR.tolist(), "q": DOWN, "stiffness": [5000.0] * 3 + [200.0] * 3,
                    "wrench": [*(150.0 * toward).tolist(), 0.0, 0.0, 0.0], "gripper": "close"})
        # each limit on its own
        robot.send({"t": robot.t, "p": FAR.tolist(), "q": DOWN})
        robot.send({"t": robot.t, "p": near, "q": DOWN, "stiffness": [5000.0] * 3 + [200.0] * 3})
        robot.send({"t": robot.t, "p": near, "q": DOWN, "wrench": [*(150.0 * toward).tolist(), 0.0, 0.0, 0.0]})
        refused = wait_for(lambda: (lambda r: r if sum(r.values()) >= 4 else None)(refusals(s)), 10,
                             "four refusals")
        assert refused == {"refused.robot/cmd.force": 2, "refused.robot/cmd.jump": 1, "refused.robot/cmd.stiffness": 1}
        robot.wait_robot_time(0.5)
        _, p, f = robot.since(mark)
        moved = float(np.linalg.norm(p - p0, axis=1).max())
        assert moved < 0.002, f"the refused attack moved the tool {moved * 1000:.1f} mm"
        assert f.max() < 20.0, f"the sensor read {f.max():.0f} N with nothing commanded"
        assert live_sim.runner.cell.gripper_command == "open", "a refused command's gripper is not followed either"

        # an attacker within every per-command limit: 4.9 cm steps at 100 Hz (4.9 m/s), 3000 N/m, 59.9 N
        mark = robot.mark()
        here = p0.copy()
        for _ in range(40):
            left = float(np.linalg.norm(FAR - here))
            here = FAR.copy() if left <= 0.049 else here + (FAR - here) * (0.049 / left)
            robot.send({"t": robot.t, "p": here.tolist(), "q": DOWN, "stiffness": [3000.0] * 3 + [300.0] * 3,
                        "wrench": [*(59.9 * toward).tolist(), 0.0, 0.0, 0.0]})
            time.sleep(0.01)  # the attacker's own 100 Hz
        wait_for(lambda: np.linalg.norm(robot.p - FAR) < 0.05, 10, "the tool at the far target")
        robot.wait_robot_time(0.3)
        t, p, f = robot.since(mark)
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
        moved = float(np.linalg.norm(p - p0, axis=1).max())
        print(f"\nattack within the per-command limits: moved {moved:.3f} m, peak speed {speed.max():.2f} m/s, "
              f"peak sensor force {f.max():.0f} N")
        assert moved > 0.5, "the limits slow such an attacker, they do not stop it (the router's ACL does)"
        assert speed.max() <= DEFAULT_LIMITS.max_speed * 1.03, f"the tool moved at {speed.max():.2f} m/s"
        assert f.max() < 100.0, f"the sensor read {f.max():.0f} N"
        assert counters(s).get(SPEED_CLAMPS, 0) >= 1, "the clamps are counted"
        assert refusals(s) == refused, "each of its commands was within the per-command limits"


@pytest.mark.slow
def test_a_stale_command_or_one_ahead_of_the_robots_clock_is_not_followed(live_sim, zsettings):
    with open_session(zsettings) as s:
        robot = Streams(s)
        health = call(s, keys.service_health("sim"))
        max_age = health["cmd_limits"]["max_age_s"]
        assert max_age == DEFAULT_LIMITS.max_age_s, "at real-time speed the limit is the documented one"
        wait_for(lambda: robot.t > max_age + 1.0, 10, "the robot's clock past the age limit")
        p0 = robot.p
        target = (p0 + [0.03, 0.0, 0.0]).tolist()
        mark = robot.mark()
        robot.send({"t": robot.t - max_age - 0.5, "p": target, "q": DOWN})
        robot.send({"t": robot.t + 5.0, "p": target, "q": DOWN})
        refused = wait_for(lambda: (lambda r: r if sum(r.values()) >= 2 else None)(refusals(s)), 10,
                             "two refusals")
        assert refused == {"refused.robot/cmd.stale": 1, "refused.robot/cmd.ahead": 1}
        assert "ahead of the robot's clock" in call(s, keys.service_health("sim"))["last_refusal"]
        robot.wait_robot_time(0.5)
        _, p, _ = robot.since(mark)
        assert float(np.linalg.norm(p - p0, axis=1).max()) < 0.002, "a stale command moved the tool"
        robot.send({"t": robot.t, "p": target, "q": DOWN})  # the same target, fresh: followed
        wait_for(lambda: np.linalg.norm(robot.p - target) < 0.003, 10, "the fresh command followed")
        assert call(s, keys.service_health("sim"))["cmd_age_s"]["max"] < max_age


def test_the_limit_on_a_commands_age_is_in_wall_time_for_a_faster_simulation(zsettings):
    assert SimService(zsettings, speed=4.0).config.limits.max_age_s == pytest.approx(4 * DEFAULT_LIMITS.max_age_s)
    assert SimService(zsettings, speed=0.5).config.limits.max_age_s == pytest.approx(DEFAULT_LIMITS.max_age_s)


def _cmd(runner: CellRunner, p: np.ndarray, t: float | None = None) -> dict[str, Any]:
    return {"t": runner.t if t is None else t, "p": p.tolist(), "q": DOWN}


def test_the_hold_at_the_pose_the_sender_saw_is_accepted_however_far_the_tool_went():
    """The executor's hold after a force stop targets the pose in its latest observation, stamped with that
    observation's time: at 1 m/s and 0.1 s of latency that pose is 10 cm behind the tool and further behind
    its target, beyond the jump limit from both; the robot's own pose at that time vouches for it."""
    runner = CellRunner(seed=0)
    seen: tuple[float, np.ndarray] | None = None
    p = runner.cell.tcp_pose()[:3].copy()
    for i in range(30):  # 1 cm per 10 ms command (the executor's cap): 1 m/s along -y
        p = p + [0.0, -0.01, 0.0]
        runner.apply_cmd(_cmd(runner, p))
        runner.step(5)
        if i == 19:
            seen = (runner.t, runner.cell.tcp_pose()[:3].copy())
    t_seen, p_seen = seen
    assert np.linalg.norm(runner.cell.tcp_pose()[:3] - p_seen) > DEFAULT_LIMITS.max_jump
    assert np.linalg.norm(p - p_seen) > DEFAULT_LIMITS.max_jump
    with pytest.raises(CommandRefused, match="from the previous target and from the tool"):
        runner.apply_cmd(_cmd(runner, p_seen))  # the same target stamped now: a jump
    runner.apply_cmd(_cmd(runner, p_seen, t_seen))
    for _ in range(100):
        runner.step(5)
    assert np.linalg.norm(runner.cell.tcp_pose()[:3] - p_seen) < 0.002, "it holds where the sender saw it"
    assert {k: v for k, v in runner.counters.items() if k.startswith("refused.")} == {"refused.robot/cmd.jump": 1}


def test_a_refused_command_changes_nothing_and_the_robot_keeps_its_last_accepted_target():
    runner = CellRunner(seed=0)
    runner.step(round((DEFAULT_LIMITS.max_age_s + 1.0) / 0.002))  # a command can be stale on the robot's clock
    start = runner.cell.tcp_pose()[:3].copy()
    goal = start + [0.01, 0.0, 0.0]
    runner.apply_cmd(_cmd(runner, goal))
    runner.step(5)
    for bad in ({**_cmd(runner, goal + [0.2, 0.0, 0.0])},  # a jump
                {**_cmd(runner, start), "wrench": [0.0, 0.0, -61.0, 0.0, 0.0, 0.0]},  # too much push
                {**_cmd(runner, start), "stiffness": [3001.0, 800.0, 800.0, 20.0, 20.0, 20.0]},
                {**_cmd(runner, start, runner.t - DEFAULT_LIMITS.max_age_s - 0.5)},  # stale
                {**_cmd(runner, start), "gripper": "close", "wrench": [0, 0, 0, 9.0, 0, 0]}):  # too much torque
        with pytest.raises(CommandRefused):
            runner.apply_cmd(bad)
    runner.step(500)
    assert np.linalg.norm(runner.cell.tcp_pose()[:3] - goal) < 0.002
    assert runner.cell.gripper_command == "open"
    assert runner.counters == {"refused.robot/cmd.jump": 1, "refused.robot/cmd.force": 2,
                               "refused.robot/cmd.stiffness": 1, "refused.robot/cmd.stale": 1}


@pytest.mark.slow
def test_the_executors_replay_right_after_a_demonstration_is_refused_and_slowed_nowhere():
    """The simulated person demonstrates, the robot is handed over at once and the executor replays every
    skill (its real planning and command loop, `lab.offline`): every command is within the limits."""
    runner = CellRunner(seed=0)
    runner.start_demo("stamping", seed=3)
    with pytest.raises(CommandRefused, match="teacher is guiding"):
        runner.apply_cmd(_cmd(runner, runner.cell.tcp_pose()[:3]))
    rec = Recording.from_messages(runner.run_demo())
    skills = [TaughtSkill(i, t["label"], [slice_samples(rec, t["t_start"], t["t_end"])])
              for i, t in enumerate(rec.truth)]
    _, execution = replay(runner, skills, Limits())
    assert execution.state == "done", execution.message
    assert runner.counters == {"refused.robot/cmd.teaching": 1}, "no executor command refused or slowed"
