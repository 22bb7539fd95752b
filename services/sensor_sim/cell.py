"""The simulated teaching cell: MuJoCo physics of the guided flange, FT sensor, gripper and objects.

`Cell` knows nothing of Zenoh or of the teacher. The flange is pulled toward a target pose by a 6-D
spring-damper (MuJoCo position actuators with damping on its six joints) plus a feed-forward wrench; in
teaching the teacher's hand sets that target, in execution `robot/cmd` does, within the robot's own limits
(`limits`: a command outside them is refused, and the target moves toward an accepted one no faster than
the speed limits). The sensor reading is the physical wrench between flange and gripper (see `model.py` for
frames and sign), plus noise and a bias added here. The gripper status is decided from the fingers' motion
and contacts: -1 empty, 0 moving, 1 holding; a grasp found that way activates a weld so the held object
stays put and is weighed.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from services.sensor_sim import model as mdl
from shared.physics import GRAVITY
from shared.robot import CommandError, Robot, RobotCommand, RobotSample
from shared.robot_limits import DEFAULT_LIMITS, CommandLimits, PoseHistory, check_command, ramp_duration, slerp

N_FLANGE_DOF = 6
#: health counter of the commands whose target the robot followed slower than sent (the speed limits)
SPEED_CLAMPS = "clamped.robot/cmd.speed"
#: s, a commanded target is reached over at least this (the executor's 100 Hz command period): a short
#: control period (a tick that came early) does not make the executor's 1 cm step a fast one
MIN_RAMP_S = 0.01

@dataclass(frozen=True)
class CellConfig:
    """Physics and sensor settings of the simulated cell."""

    force_noise: float = 0.05  # N, white noise std per axis (a good 6-axis sensor: 0.02..0.1)
    torque_noise: float = 0.003  # Nm, white noise std per axis
    force_bias: float = 0.02  # N, std of the per-demonstration bias per axis (kept small: weight within 1 %)
    torque_bias: float = 0.0015  # Nm, std of the per-demonstration bias per axis
    stiffness: tuple[float, ...] = (800.0, 800.0, 800.0, 20.0, 20.0, 20.0)  # default coupling, N/m and Nm/rad
    damping_ratio: float = 1.0  # of the coupling, per axis, against the guided mass
    finger_speed: float = 0.07  # m/s per finger: a full stroke takes about 0.6 s
    limits: CommandLimits = DEFAULT_LIMITS  # what the robot accepts from robot/cmd


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (numpy's np.cross costs ~20 us per call)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion [w, x, y, z]."""
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, float))
    return out.reshape(3, 3)


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mat2Quat(out, np.ascontiguousarray(r, float).reshape(9))
    return out


def tool_wrench(q_sensor: np.ndarray, mass: float, com: np.ndarray) -> np.ndarray:
    """The static load of a tool on the sensor in the sensor frame (what `robot/ft` reads at rest)."""
    g_s = quat_to_mat(q_sensor).T @ np.array([0.0, 0.0, -GRAVITY])
    f = mass * g_s
    return np.concatenate([f, _cross(np.asarray(com, float), f)])


DEFAULT_CONFIG = CellConfig()


@dataclass
class Samples:
    """What `Cell.step(n)` measured: one row per physics step (500 Hz)."""

    t: np.ndarray  # (n,)
    ft: np.ndarray  # (n, 6) raw sensor reading incl. noise and bias
    pose: np.ndarray  # (n, 7) tool-centre pose
    width: np.ndarray  # (n,) gripper opening 0..1
    ncon: np.ndarray  # (n,) number of MuJoCo contacts after each step (dates a touch to its physics step)


class Cell(Robot):
    """The physics of one teaching cell for one layout and tool; `t0` continues the clock of a previous cell."""

    def __init__(self, layout: mdl.Layout, tool: mdl.ToolSpec, seed: int = 0,
                 config: CellConfig = DEFAULT_CONFIG, t0: float = 0.0, counters: Counter[str] | None = None) -> None:
        self.layout = layout
        #: what the robot side clamped (`SPEED_CLAMPS`); a runner shares one over the cells it makes
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.tool_spec = tool
        self.config = config
        self.t0 = t0
        self._rng = np.random.default_rng(seed)
        self.m: mujoco.MjModel | None = None
        self.d: mujoco.MjData | None = None
        self._bias = np.concatenate([self._rng.normal(0, config.force_bias, 3),
                                     self._rng.normal(0, config.torque_bias, 3)])
        self._noise_std = np.array([config.force_noise] * 3 + [config.torque_noise] * 3)

    # ----- Robot interface -------------------------------------------------------------------------------
    def connect(self) -> None:
        m = mdl.build_model(self.layout, self.tool_spec)
        d = mujoco.MjData(m)
        self.m, self.d = m, d
        self._ctrl_view, self._sensor_view = d.ctrl, d.sensordata  # views into mjData, made once
        self._flange_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("x", "y", "z", "rz", "ry", "rx")])
        dof0 = int(m.jnt_dofadr[m.joint("x").id])
        if dof0 != 0 or m.jnt_dofadr[m.joint("rx").id] != N_FLANGE_DOF - 1:
            raise RuntimeError("the cell model must list the flange joints first")
        self._finger_qadr = np.array([m.jnt_qposadr[m.joint(f"finger_{s}").id] for s in "lr"])
        self._finger_dadr = np.array([m.jnt_dofadr[m.joint(f"finger_{s}").id] for s in "lr"])
        self._gripper_body = m.body("gripper").id
        self._tcp_site = m.site("tcp").id
        self._ft_site = m.site("ft").id
        self._finger_geoms = {m.geom(f"finger_{s}").id for s in "lr"}
        gripper_geoms = [i for i in range(m.ngeom) if self._in_subtree(m.geom_bodyid[i], self._gripper_body)]
        self._gripper_geom_mask = np.zeros(m.ngeom, bool)
        self._gripper_geom_mask[gripper_geoms] = True
        self._object_body = {n: m.body(n).id for n in self.layout.objects}
        self._object_geoms = {n: np.flatnonzero(m.geom_bodyid == b) for n, b in self._object_body.items()}
        self._object_geom_mask = np.zeros(m.ngeom, bool)
        for g in self._object_geoms.values():
            self._object_geom_mask[g] = True
        self._standin = {n: m.body(f"held_{n}").id for n in self.layout.objects}
        self._standin_geoms = {n: np.flatnonzero(m.geom_bodyid == b) for n, b in self._standin.items()}
        self._object_rgba = {n: m.geom_rgba[g].copy() for n, g in self._object_geoms.items()}
        self._subtree = [b for b in range(m.nbody) if self._in_subtree(b, self._gripper_body)]
        self._jac_p = np.zeros((3, m.nv))
        self._jac_r = np.zeros((3, m.nv))
        self._stiffness = np.array(self.config.stiffness, float)
        self._guided_mass = float(m.body_subtreemass[m.body("flange").id])
        self._set_gains(self._stiffness)
        self._wrench = np.zeros(6)
        self._push = np.zeros(6)
        self.held: str | None = None
        self._finger_goal = mdl.FINGER_TRAVEL
        self._grip_cmd = "open"
        self._grip_cmd_t = -1.0
        self._grip_settled = True
        self._still_since: float | None = None
        self._status = -1
        # home: tool pointing down, fingers open
        d.qpos[self._finger_qadr] = mdl.FINGER_TRAVEL
        d.ctrl[6:8] = mdl.FINGER_TRAVEL
        # the tool-centre target: the latest accepted one, where the impedance pulls now (`_ref`, on its way
        # there at most at the speed limits) and, while it is not there yet, the commanded goal
        self._accepted = np.array([*mdl.HOME_P, *mdl.DOWN_Q])
        self._ref = self._accepted.copy()
        self._goal: np.ndarray | None = None
        self._new_goal = False  # an accepted goal whose ramp starts with the next control period
        self._ramp_from = self._ref
        self._ramp_s = self._ramp_done_s = 0.0  # the ramp's duration and how much of it is done (s)
        self._history = PoseHistory(self.config.limits.max_age_s)
        self._target = self._flange_target(np.array(mdl.HOME_P), np.array(mdl.DOWN_Q))
        d.qpos[self._flange_qadr] = self._target
        d.ctrl[:6] = self._target
        mujoco.mj_forward(m, d)
        if self.layout.held:
            self._hold_from_start(self.layout.held)
        self._tool = self._compute_tool()
        self._last = RobotSample(self.t, np.zeros(6), self.tcp_pose(), self.width, self._status)
        self._settle(0.1)

    def disconnect(self) -> None:
        self.m = self.d = None

    @property
    def is_connected(self) -> bool:
        return self.d is not None

    def read(self) -> RobotSample:
        return self._last

    def send(self, cmd: RobotCommand) -> None:
        """A command within the robot's limits (`limits.check_command`, else `CommandRefused` and nothing
        changes); its target is then approached at most at the speed limits, its wrench and stiffness apply."""
        check_command(cmd, self.t, self._accepted, self._last.pose, self._history, self.config.limits)
        self._accepted = np.concatenate([cmd.p, cmd.q])
        self._goal = self._accepted.copy()
        self._new_goal = True
        self._set_wrench_and_gains(cmd.wrench, cmd.stiffness)
        if cmd.gripper is not None:
            self.set_gripper(cmd.gripper)

    @property
    def tool(self) -> dict[str, Any]:
        """Gripper (with add-on) plus the held object: mass and centre of mass in the sensor frame."""
        return self._tool

    def _compute_tool(self) -> dict[str, Any]:
        m, d = self._model()
        mujoco.mj_kinematics(m, d)
        mass = float(sum(m.body_mass[b] for b in self._subtree))
        com_w = sum(d.xipos[b] * m.body_mass[b] for b in self._subtree) / mass
        r = d.site_xmat[self._ft_site].reshape(3, 3)
        com_s = r.T @ (com_w - d.site_xpos[self._ft_site])
        name = self.tool_spec.name if self.held is None else f"{self.tool_spec.name}+{self.held}"
        return {"name": name, "mass": round(mass, 6), "com": [round(float(c), 6) for c in com_s]}

    # ----- commands ----------------------------------------------------------------------------------------
    def set_target(self, p: np.ndarray, q: np.ndarray, wrench: np.ndarray | None = None,
                   stiffness: np.ndarray | None = None) -> None:
        """Tool-centre target pose (base frame), optional feed-forward wrench at the TCP and stiffness, as the
        teacher's hand sets it: at once, without the limits of `send`."""
        p, q = np.asarray(p, float), np.asarray(q, float)
        self._accepted = self._ref = np.concatenate([p, q])
        self._goal = None
        self._target = self._flange_target(p, q)
        self._set_wrench_and_gains(wrench, stiffness)

    def _set_wrench_and_gains(self, wrench: np.ndarray | None, stiffness: np.ndarray | None) -> None:
        self._wrench = np.zeros(6) if wrench is None else np.asarray(wrench, float)
        k = np.array(self.config.stiffness, float) if stiffness is None else np.asarray(stiffness, float)
        if not np.array_equal(k, self._stiffness):
            self._set_gains(k)

    def push_gripper(self, wrench: np.ndarray | None) -> None:
        """A person pushes the gripper below the sensor: [force, torque] at the TCP, base frame (None: let go)."""
        self._push = np.zeros(6) if wrench is None else np.asarray(wrench, float)

    def set_gripper(self, cmd: str) -> None:
        if cmd not in ("open", "close"):
            raise CommandError(f"unknown gripper command {cmd!r}; expected 'open' or 'close'")
        if cmd == self._grip_cmd:
            return
        self._grip_cmd = cmd
        self._grip_cmd_t = self.t
        self._grip_settled = False
        self._status = 0
        self._finger_goal = 0.0 if cmd == "close" else mdl.FINGER_TRAVEL
        if cmd == "open" and self.held is not None:
            self._release()

    def toggle_gripper(self) -> str:
        """The gripper pedal: close an open gripper, open a closed one; returns the new command."""
        self.set_gripper("close" if self._grip_cmd == "open" else "open")
        return self._grip_cmd

    # ----- stepping ----------------------------------------------------------------------------------------
    def step(self, n: int) -> Samples:
        """Advance n physics steps (2 ms each), moving the flange target linearly to the latest target (a
        commanded one: as far along its ramp, `follow_for`, as these n steps go)."""
        m, d = self._model()
        c = self.config
        if self._goal is not None:
            if self._new_goal:
                self.follow_for(n)
            self._advance_ramp(n * m.opt.timestep)
        ctrl = np.empty((n, 8))
        steps = np.arange(1, n + 1)
        ctrl[:, :6] = d.ctrl[:6] + (steps / n)[:, None] * (self._target - d.ctrl[:6])
        goal = self._finger_goal
        f0 = float(d.ctrl[6])
        if f0 == goal:
            ctrl[:, 6:8] = goal
        else:
            travel = np.minimum(steps * (c.finger_speed * m.opt.timestep), abs(goal - f0))
            ctrl[:, 6] = ctrl[:, 7] = f0 + travel if goal > f0 else f0 - travel
        self._apply_forces()
        raw = np.empty((n, m.nsensordata))
        ncon = np.empty(n, np.int32)
        ctrl_view, sensors, mj_step = self._ctrl_view, self._sensor_view, mujoco.mj_step
        for i in range(n):
            ctrl_view[:] = ctrl[i]
            mj_step(m, d)
            raw[i] = sensors
            ncon[i] = d.ncon
        ft = -raw[:, :6]
        t = np.round(self.t0 + d.time - m.opt.timestep * np.arange(n - 1, -1, -1), 6)
        ft += self._bias + self._rng.standard_normal((n, 6)) * self._noise_std
        pose = raw[:, 6:13].copy()
        pose[pose[:, 4] < 0, 3:] *= -1  # one hemisphere: the tool points down, so qx stays positive
        self._update_gripper()
        self._last = RobotSample(float(t[-1]), ft[-1], pose[-1], self.width, self._status)
        self._history.add(float(t[-1]), pose[-1].copy())
        width = np.clip(raw[:, 13:15].sum(1) / (2 * mdl.FINGER_TRAVEL), 0.0, 1.0)
        return Samples(t, ft, pose, width, ncon)

    # ----- state ---------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return round(self.t0 + (self.d.time if self.d is not None else 0.0), 6)

    @property
    def width(self) -> float:
        q = self.d.qpos[self._finger_qadr]
        return float(min(1.0, max(0.0, (q[0] + q[1]) / (2 * mdl.FINGER_TRAVEL))))

    @property
    def status(self) -> int:
        return self._status

    @property
    def gripper_command(self) -> str:
        return self._grip_cmd

    def tcp_pose(self) -> np.ndarray:
        d = self.d
        q = mat_to_quat(d.site_xmat[self._tcp_site])
        if q[1] < 0:
            q = -q
        return np.concatenate([d.site_xpos[self._tcp_site], q])

    def contact_wrench(self, ft: np.ndarray | None = None) -> np.ndarray:
        """The latest reading with the tool's static load removed, in the base frame [f, tau about sensor]."""
        ft = self._last.ft if ft is None else ft
        tool = self.tool
        q = self.tcp_pose()[3:]
        w = ft - tool_wrench(q, tool["mass"], np.array(tool["com"]))
        r = quat_to_mat(q)
        return np.concatenate([r @ w[:3], r @ w[3:]])

    def env_contacts(self) -> list[tuple[str, str]]:
        """Contacts between the robot (gripper, fingers, held object) and the environment, as geom names.

        While the fingers move, their contacts with a free object are grasping, not environment contacts.
        """
        m, d = self._model()
        if d.ncon == 0:
            return []
        g = d.contact.geom[: d.ncon]
        robot = self._gripper_geom_mask
        r1, r2 = robot[g[:, 0]], robot[g[:, 1]]
        sel = r1 != r2
        if not sel.any():
            return []
        out = []
        for a, b in g[sel]:
            rg, eg = (a, b) if robot[a] else (b, a)
            if self._status == 0 and rg in self._finger_geoms and self._object_geom_mask[eg]:
                continue
            out.append((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, rg) or str(rg),
                        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, eg) or str(eg)))
        return out

    def in_contact(self) -> bool:
        return bool(self.env_contacts())

    def object_pose(self, name: str) -> np.ndarray:
        """[x, y, z, qw, qx, qy, qz] of a movable object's origin (bottom centre)."""
        b = self._standin[name] if name == self.held else self._object_body[name]
        return np.concatenate([self.d.xpos[b], self.d.xquat[b]])

    def reset_objects(self) -> None:
        """Put every movable object back where the layout has it (for executing a taught task again)."""
        m, d = self._model()
        if self.held is not None:
            self._release()
        for name, (x, y, yaw) in self.layout.objects.items():
            adr = m.jnt_qposadr[m.joint(name).id]
            d.qpos[adr:adr + 7] = [x, y, 0.0, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
            dadr = m.jnt_dofadr[m.joint(name).id]
            d.qvel[dadr:dadr + 6] = 0
        mujoco.mj_forward(m, d)

    # ----- internals ---------------------------------------------------------------------------------------
    def _model(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.m is None or self.d is None:
            raise RuntimeError("the cell is not connected; call connect() first")
        return self.m, self.d

    def _in_subtree(self, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = self.m.body_parentid[body]
        return False

    def follow_for(self, n: int) -> None:
        """The next n physics steps are one control period (the time until the next `robot/cmd` can act): a
        newly accepted target is reached at a steady speed over that period (at least `MIN_RAMP_S`), or
        later where the speed limits need it (counted as a clamp)."""
        if self._goal is None or not self._new_goal:
            return
        self._new_goal = False
        self._ramp_from = self._ref
        g = self._goal
        self._ramp_s, clamped = ramp_duration(self._ref[:3], self._ref[3:], g[:3], g[3:],
                                              max(n * mdl.TIMESTEP, MIN_RAMP_S), self.config.limits)
        self._ramp_done_s = 0.0
        if clamped:
            self.counters[SPEED_CLAMPS] += 1

    def _advance_ramp(self, dt: float) -> None:
        """Move the internal target dt s further along its ramp to the commanded goal."""
        self._ramp_done_s += dt
        u = min(1.0, self._ramp_done_s / self._ramp_s)
        a, g = self._ramp_from, self._goal
        self._ref = g if u >= 1.0 else np.concatenate([a[:3] + u * (g[:3] - a[:3]), slerp(a[3:], g[3:], u)])
        self._target = self._flange_target(self._ref[:3], self._ref[3:])
        if u >= 1.0:
            self._goal = None

    def _set_gains(self, k: np.ndarray) -> None:
        m = self.m
        self._stiffness = k.copy()
        inertia = np.array([self._guided_mass] * 3 + [0.012] * 3)
        kv = 2 * self.config.damping_ratio * np.sqrt(np.maximum(k, 1e-9) * inertia)
        for i in range(N_FLANGE_DOF):
            m.actuator_gainprm[i, 0] = k[i]
            m.actuator_biasprm[i, 1] = -k[i]
            m.actuator_biasprm[i, 2] = -kv[i]

    def _flange_target(self, p_tcp: np.ndarray, q_tcp: np.ndarray) -> np.ndarray:
        """Flange joint values (x, y, z, rz, ry, rx) that put the tool-centre point at (p, q)."""
        r_tcp = quat_to_mat(q_tcp / np.linalg.norm(q_tcp))
        r_f = r_tcp @ quat_to_mat(np.array(mdl.DOWN_Q)).T
        pos = p_tcp - r_tcp @ np.array([0.0, 0.0, mdl.SENSOR_TO_TCP])
        a = math.atan2(r_f[1, 0], r_f[0, 0])
        b = -math.asin(max(-1.0, min(1.0, r_f[2, 0])))
        c = math.atan2(r_f[2, 1], r_f[2, 2])
        # unwrap the yaw to the current one, so a target never spins the flange the long way round
        if self.d is not None:
            a0 = self.d.qpos[self._flange_qadr[3]]
            a = a0 + (a - a0 + math.pi) % (2 * math.pi) - math.pi
        return np.array([*pos, a, b, c])

    def _apply_forces(self) -> None:
        """Feed-forward wrench at the TCP onto the flange joints; the person's push on the gripper body."""
        m, d = self._model()
        d.qfrc_applied[:] = 0
        f = self._wrench[:3].copy()
        if np.any(self._wrench):
            mujoco.mj_jacSite(m, d, self._jac_p, self._jac_r, self._tcp_site)
            d.qfrc_applied[:N_FLANGE_DOF] += (self._jac_p[:, :N_FLANGE_DOF].T @ f
                                              + self._jac_r[:, :N_FLANGE_DOF].T @ self._wrench[3:])
        xf = d.xfrc_applied[self._gripper_body]
        xf[:3] = self._push[:3]
        if np.any(self._push):
            lever = d.site_xpos[self._tcp_site] - d.xipos[self._gripper_body]
            xf[3:] = self._push[3:] + _cross(lever, self._push[:3])
        else:
            xf[3:] = 0.0

    def _settle(self, seconds: float) -> None:
        """Let objects come to rest before anything is measured (the clock starts after this)."""
        m, d = self._model()
        for _ in range(int(seconds / m.opt.timestep)):
            mujoco.mj_step(m, d)
        self.t0 -= d.time
        self._last = RobotSample(self.t, -d.sensordata[:6] + self._bias, self.tcp_pose(), self.width, self._status)

    def _grasped_object(self) -> str | None:
        """The object both fingers touch, if any."""
        d = self.d
        if d.ncon == 0:
            return None
        g = d.contact.geom[: d.ncon]
        fl, fr = (self.m.geom(f"finger_{s}").id for s in "lr")
        for name, geoms in self._object_geoms.items():
            touch_l = np.any((np.isin(g[:, 0], geoms) & (g[:, 1] == fl)) | (np.isin(g[:, 1], geoms) & (g[:, 0] == fl)))
            touch_r = np.any((np.isin(g[:, 0], geoms) & (g[:, 1] == fr)) | (np.isin(g[:, 1], geoms) & (g[:, 0] == fr)))
            if touch_l and touch_r:
                return name
        return None

    def _update_gripper(self) -> None:
        """Decide the status from the fingers: moving while they move, then holding or empty."""
        if self._grip_settled:
            return
        d = self.d
        v = float(np.max(np.abs(d.qvel[self._finger_dadr])))
        started = self.t - self._grip_cmd_t > 0.04
        goal = 0.0 if self._grip_cmd == "close" else mdl.FINGER_TRAVEL
        at_goal = bool(np.all(np.abs(d.qpos[self._finger_qadr] - goal) < 5e-4))
        if not started or v > 0.003:
            self._still_since = None
            return
        if self._still_since is None:
            self._still_since = self.t
        stalled = self.t - self._still_since > 0.1  # blocked (e.g. a finger against a fixture): it stops
        if self._grip_cmd == "close":
            obj = self._grasped_object()
            if obj is not None:
                self._start_holding(obj)
                self._status = 1
            elif at_goal or stalled:
                self._status = -1
            else:
                return
        elif at_goal or stalled:
            self._status = -1
        else:
            return
        self._grip_settled = True
        self._still_since = None

    def _hold_from_start(self, name: str) -> None:
        """Start state with `name` already between the closed fingers."""
        m, d = self._model()
        spec = mdl.OBJECTS[name]
        tcp = self.tcp_pose()
        adr = m.jnt_qposadr[m.joint(name).id]
        d.qpos[adr:adr + 3] = tcp[:3] - np.array([0, 0, spec.grasp_height])
        d.qpos[adr + 3:adr + 7] = [1, 0, 0, 0]
        d.qpos[self._finger_qadr] = spec.parts[-1].half[0]
        d.ctrl[6:8] = spec.parts[-1].half[0]
        self._grip_cmd = "close"
        mujoco.mj_forward(m, d)
        self._start_holding(name)

    def _start_holding(self, name: str) -> None:
        """A physical grasp was found: the stand-in inside the gripper takes the object's place, pose and mass."""
        m, d = self._model()
        b, h, gb = self._object_body[name], self._standin[name], self._gripper_body
        m.body_pos[h] = d.xmat[gb].reshape(3, 3).T @ (d.xpos[b] - d.xpos[gb])
        qinv = np.empty(4)
        mujoco.mju_negQuat(qinv, d.xquat[gb])
        mujoco.mju_mulQuat(m.body_quat[h], qinv, d.xquat[b])
        for attr in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
            getattr(m, attr)[h] = getattr(m, attr)[b]
        m.geom_contype[self._standin_geoms[name]] = mdl.HELD_CONTYPE
        m.geom_conaffinity[self._standin_geoms[name]] = mdl.HELD_CONAFFINITY
        m.body_contype[h], m.body_conaffinity[h] = mdl.HELD_CONTYPE, mdl.HELD_CONAFFINITY  # broadphase filter
        m.geom_rgba[self._standin_geoms[name]] = self._object_rgba[name]
        self._park(name, True)
        self._finger_goal = float(np.mean(d.qpos[self._finger_qadr]))
        self.held = name
        self._status = 1
        mujoco.mj_forward(m, d)
        self._tool = self._compute_tool()

    def _release(self) -> None:
        """The fingers open: the free object comes back where the stand-in is, moving as the gripper did."""
        m, d = self._model()
        name = self.held
        h = self._standin[name]
        adr = m.jnt_qposadr[m.joint(name).id]
        dadr = m.jnt_dofadr[m.joint(name).id]
        d.qpos[adr:adr + 3] = d.xpos[h]
        d.qpos[adr + 3:adr + 7] = d.xquat[h]
        d.qvel[dadr:dadr + 3] = d.qvel[:3]
        d.qvel[dadr + 3:dadr + 6] = 0.0
        self._park(name, False)
        m.geom_contype[self._standin_geoms[name]] = 0
        m.geom_conaffinity[self._standin_geoms[name]] = 0
        m.body_contype[h] = m.body_conaffinity[h] = 0
        m.geom_rgba[self._standin_geoms[name]] = 0.0
        m.body_mass[h] = 0.0
        m.body_inertia[h] = 0.0
        self.held = None
        mujoco.mj_forward(m, d)
        self._tool = self._compute_tool()

    def _park(self, name: str, parked: bool) -> None:
        """A parked free object floats where it is without collisions or colour (its stand-in is shown)."""
        m, d = self._model()
        g = self._object_geoms[name]
        m.geom_contype[g] = 0 if parked else 1
        m.geom_conaffinity[g] = 0 if parked else 1
        m.body_contype[self._object_body[name]] = m.body_conaffinity[self._object_body[name]] = 0 if parked else 1
        m.geom_rgba[g] = 0.0 if parked else self._object_rgba[name]
        m.body_gravcomp[self._object_body[name]] = 1.0 if parked else 0.0
        dadr = m.jnt_dofadr[m.joint(name).id]
        d.qvel[dadr:dadr + 6] = 0.0
