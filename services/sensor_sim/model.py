"""The MuJoCo teaching cell as a model builder: table, task objects, guided flange, FT-sensor site, gripper.

Frames (all lengths in metres):

- base frame: x forward, y left, z up; the table top is the plane z = 0.
- flange: a body with three slide joints (x, y, z in the base frame) and three hinges (intrinsic z-y-x),
  pulled by position actuators with damping (the 6-D impedance) and gravity-compensated, as a robot
  in hand-guiding mode is.
- sensor frame (site ``ft``): at the flange/gripper interface, z along the tool (down when the gripper
  points down). MuJoCo's force/torque sensors there give the wrench the flange exerts on the gripper
  subtree; the cell negates it, so a reading is the load on the sensor: at rest the gripper's weight
  points along -z of the base frame, and a contact force on the tool adds to it as it acts on the tool.
- tool-centre point (site ``tcp``): between the fingertips, ``SENSOR_TO_TCP`` along the sensor's z,
  same orientation as the sensor frame.

The scene holds only the objects a scenario needs (``Layout``), so a step stays cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

TIMESTEP = 0.002
#: distance from the sensor origin to the tool-centre point along the sensor's z axis
SENSOR_TO_TCP = 0.14
#: half of the largest finger gap (each finger's travel); width 1.0 = gap 2 * FINGER_TRAVEL
FINGER_TRAVEL = 0.04
FINGER_HALF_X = 0.006
#: free-space home pose of the tool-centre point
HOME_P = (0.40, 0.0, 0.25)
#: tool pointing straight down, as [w, x, y, z]: 180 degrees about the base x axis
DOWN_Q = (0.0, 1.0, 0.0, 0.0)

TABLE_HALF = (0.45, 0.45, 0.02)
TABLE_CENTRE = (0.40, 0.0)


@dataclass(frozen=True)
class BoxPart:
    """One box geom of an object: half sizes and centre relative to the object's origin (on its base)."""

    half: tuple[float, float, float]
    pos: tuple[float, float, float]
    mass: float


@dataclass(frozen=True)
class ObjectSpec:
    """A movable task object; its origin is the centre of its bottom face."""

    name: str
    parts: tuple[BoxPart, ...]
    #: tcp height above the object's bottom face for a grasp (fingers around the handle)
    grasp_height: float
    rgba: str = "0.8 0.5 0.2 1"

    @property
    def mass(self) -> float:
        return sum(p.mass for p in self.parts)

    @property
    def height(self) -> float:
        return max(p.pos[2] + p.half[2] for p in self.parts)


#: the movable objects of the thesis's tasks
OBJECTS: dict[str, ObjectSpec] = {
    "stamp": ObjectSpec("stamp", (BoxPart((0.025, 0.02, 0.008), (0, 0, 0.008), 0.12),
                                  BoxPart((0.011, 0.011, 0.03), (0, 0, 0.046), 0.05)), 0.030, "0.6 0.3 0.1 1"),
    "glue_stick": ObjectSpec("glue_stick", (BoxPart((0.011, 0.011, 0.05), (0, 0, 0.05), 0.06),), 0.050,
                             "0.9 0.9 0.2 1"),
    "part": ObjectSpec("part", (BoxPart((0.056, 0.056, 0.006), (0, 0, 0.006), 0.12),
                                BoxPart((0.012, 0.012, 0.02), (0, 0, 0.032), 0.03)), 0.022, "0.3 0.5 0.9 1"),
    "peg": ObjectSpec("peg", (BoxPart((0.01, 0.01, 0.04), (0, 0, 0.04), 0.06),), 0.045, "0.2 0.7 0.3 1"),
    "block": ObjectSpec("block", (BoxPart((0.015, 0.015, 0.025), (0, 0, 0.025), 0.10),), 0.020, "0.7 0.2 0.7 1"),
}

#: fixed fixtures: ink pad, marked areas, the block with a chamfered hole, the disc whose outline is followed
INK_PAD_HALF = (0.045, 0.035, 0.006)
AREA_HALF = (0.07, 0.05, 0.0005)
HOLE_HALF = 0.014  # square hole in the rigid block, half side (peg half side 0.01)
#: the hole's sprung liner: per side a slider with two horizontal capsule ribs that the peg pushes outward
#: (a snug fit: the ribs' preload gives the friction a person feels along the insertion)
LINER_RIB_RADIUS = 0.004
LINER_REST = 0.0099  # rib surface at rest, from the hole axis: 0.1 mm interference with the peg
LINER_STIFFNESS = 2500.0  # N/m per side
LINER_PRELOAD = 0.0017  # m of spring compression at rest (against the stop): 4.25 N per side
LINER_FRICTION = 0.6
HOLE_OUTER = 0.05
HOLE_HEIGHT = 0.04
HOLE_DEPTH = 0.03
HOLE_CHAMFER = 0.005
DISC_RADIUS = 0.06
DISC_HALF_HEIGHT = 0.03
FIXTURES: tuple[str, ...] = ("ink_pad", "paper", "glue_area", "hole_block", "disc")


@dataclass(frozen=True)
class ToolSpec:
    """What hangs below the sensor besides the fingers: the gripper housing and an optional add-on."""

    name: str
    housing_mass: float = 0.75
    #: extra mass (camera, adapter) and its position in the sensor frame
    addon_mass: float = 0.0
    addon_pos: tuple[float, float, float] = (0.0, 0.0, 0.03)


#: the tools a demonstration is randomised over
TOOLS: tuple[ToolSpec, ...] = (
    ToolSpec("gripper"),
    ToolSpec("gripper+camera", addon_mass=0.22, addon_pos=(0.035, 0.0, 0.03)),
    ToolSpec("light-gripper", housing_mass=0.52),
    ToolSpec("gripper+adapter", addon_mass=0.35, addon_pos=(0.0, 0.01, 0.005)),
)
#: tools only used when asked for by name: never in a default data set, for tests of generalisation
UNSEEN_TOOLS: tuple[ToolSpec, ...] = (
    ToolSpec("gripper+tool-changer", housing_mass=0.9, addon_mass=0.55, addon_pos=(0.03, -0.025, 0.045)),
)


def tool_spec(name: str) -> ToolSpec:
    """The tool called `name`, from `TOOLS` or `UNSEEN_TOOLS`; ValueError listing the names otherwise."""
    for t in TOOLS + UNSEEN_TOOLS:
        if t.name == name:
            return t
    raise ValueError(f"unknown tool {name!r}; expected one of: {', '.join(t.name for t in TOOLS + UNSEEN_TOOLS)}")


@dataclass
class Layout:
    """Where things are: object name -> (x, y, yaw) of its bottom centre on the table, plus surface friction."""

    objects: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    fixtures: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    friction: float = 0.6
    #: an object that starts in the gripper (the thesis fig. 3.2 sequence starts holding the peg)
    held: str | None = None

    def as_dict(self) -> dict[str, object]:
        return {"objects": {k: list(v) for k, v in self.objects.items()},
                "fixtures": {k: list(v) for k, v in self.fixtures.items()},
                "friction": self.friction, "held": self.held}


def _fmt(v: tuple[float, ...] | list[float] | np.ndarray) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _box(name: str, half: tuple[float, ...], pos: tuple[float, ...], rgba: str, extra: str = "") -> str:
    return f'<geom name="{name}" type="box" size="{_fmt(half)}" pos="{_fmt(pos)}" rgba="{rgba}" {extra}/>'


def _hole_block(x: float, y: float, yaw: float) -> str:
    """A block with a square hole whose top edges are chamfered (45-degree slopes)."""
    h, w, top, c = HOLE_HALF, HOLE_OUTER, HOLE_HEIGHT, HOLE_CHAMFER
    bottom = top - HOLE_DEPTH
    rgba = "0.55 0.55 0.6 1"
    geoms = [_box("hole_bottom", (w, w, bottom / 2), (0, 0, bottom / 2), rgba)]
    wall_h = (top - bottom) / 2
    # four walls around the hole, each as long as needed to close the corners
    wz, zc = wall_h - c / 2, bottom + wall_h - c / 2
    off = (w + h) / 2
    geoms.append(_box("hole_wall_px", ((w - h) / 2, w, wz), (off, 0, zc), rgba))
    geoms.append(_box("hole_wall_nx", ((w - h) / 2, w, wz), (-off, 0, zc), rgba))
    geoms.append(_box("hole_wall_py", (h, (w - h) / 2, wz), (0, off, zc), rgba))
    geoms.append(_box("hole_wall_ny", (h, (w - h) / 2, wz), (0, -off, zc), rgba))
    # chamfers: a slab per side whose inner face runs from (h, top - c) up to (h + c, top)
    t = c / 4
    face = c * math.sqrt(2) / 2
    for side, (ax, sx) in {"px": (0, 1), "nx": (0, -1), "py": (1, 1), "ny": (1, -1)}.items():
        mx, mz = h + c / 2, top - c / 2
        # move behind the face along the outward-down normal (1, -1)/sqrt(2)
        cx, cz = mx + t / math.sqrt(2), mz - t / math.sqrt(2)
        s22 = math.sin(math.pi / 8)
        if ax == 0:  # slab tilted about y so that its local z runs up the slope
            pos = (sx * cx, 0, cz)
            quat = (math.cos(math.pi / 8), 0, sx * s22, 0)
            half = (t, h + c, face)
        else:
            pos = (0, sx * cx, cz)
            quat = (math.cos(math.pi / 8), -sx * s22, 0, 0)
            half = (h + c, t, face)
        geoms.append(f'<geom name="hole_chamfer_{side}" type="box" size="{_fmt(half)}" pos="{_fmt(pos)}" '
                     f'quat="{_fmt(quat)}" rgba="{rgba}"/>')
        # the top rim outside the chamfer
        rim_half_w = (w - h - c) / 2
        rim_c = h + c + rim_half_w
        rim_z = top - c / 2
        if ax == 0:
            geoms.append(_box(f"hole_rim_{side}", (rim_half_w, w, c / 2), (sx * rim_c, 0, rim_z), rgba))
        else:
            geoms.append(_box(f"hole_rim_{side}", (h + c, rim_half_w, c / 2), (0, sx * rim_c, rim_z), rgba))
    return (f'<body name="hole_block" pos="{x:.6g} {y:.6g} 0" quat="{_fmt(_yaw_quat(yaw))}">'
            + "".join(geoms) + _hole_liner(bottom, top - c) + "</body>")


def _hole_liner(bottom: float, top: float) -> str:
    """Four sprung sliders inside the hole, each with two ribs (capsules along its wall).

    At rest each slider sits on its stop LINER_REST from the axis, pushed inward by its preloaded spring;
    the peg deflects it outward, so the peg is pressed by the springs and slides against the ribs'
    friction. The ribs collide with the peg (free or held) but not with each other or the gripper; their
    contacts keep the default stiffness (`solmix`), not the softer `TOOL_SOLREF` of a held object.
    """
    r, half_len = LINER_RIB_RADIUS, 0.008
    axis_off = LINER_REST + r
    ribs_z = (top - 0.004, bottom + 0.008)
    out = []
    for side, (ax, sx) in {"px": (0, 1), "nx": (0, -1), "py": (1, 1), "ny": (1, -1)}.items():
        normal = (sx, 0, 0) if ax == 0 else (0, sx, 0)
        pos = (sx * axis_off, 0, 0) if ax == 0 else (0, sx * axis_off, 0)
        along = "0 1 0" if ax == 0 else "1 0 0"
        ribs = "".join(
            f'<geom name="liner_{side}_{i}" type="capsule" size="{r:.6g} {half_len:.6g}" pos="0 0 {z:.6g}" '
            f'zaxis="{along}" mass="0.01" friction="{LINER_FRICTION:.4g} 0.005 0.0001" solmix="100" '
            f'rgba="0.3 0.3 0.35 1" '
            f'contype="8" conaffinity="3"/>'
            for i, z in enumerate(ribs_z))
        out.append(
            f'<body name="liner_{side}" pos="{_fmt(pos)}">'
            f'<joint name="liner_{side}" type="slide" axis="{_fmt(normal)}" range="0 {2 * r:.6g}" '
            f'stiffness="{LINER_STIFFNESS:.6g}" springref="{-LINER_PRELOAD:.6g}" damping="8" armature="0.05" '
            f'solreflimit="0.004 1"/>'
            f'{ribs}</body>')
    return "".join(out)


def _fixture(name: str, x: float, y: float, yaw: float) -> str:
    q = _fmt(_yaw_quat(yaw))
    if name == "ink_pad":
        return (f'<body name="ink_pad" pos="{x:.6g} {y:.6g} 0" quat="{q}">'
                + _box("ink_pad", INK_PAD_HALF, (0, 0, INK_PAD_HALF[2]), "0.1 0.1 0.3 1") + "</body>")
    if name in ("paper", "glue_area"):
        rgba = "0.95 0.95 0.9 1" if name == "paper" else "0.9 0.6 0.6 1"
        return (f'<body name="{name}" pos="{x:.6g} {y:.6g} 0" quat="{q}">'
                + _box(name, AREA_HALF, (0, 0, AREA_HALF[2]), rgba) + "</body>")
    if name == "hole_block":
        return _hole_block(x, y, yaw)
    if name == "disc":
        return (f'<body name="disc" pos="{x:.6g} {y:.6g} 0"><geom name="disc" type="cylinder" '
                f'size="{DISC_RADIUS} {DISC_HALF_HEIGHT}" pos="0 0 {DISC_HALF_HEIGHT}" rgba="0.4 0.4 0.4 1"/></body>')
    raise ValueError(f"unknown fixture {name!r}; expected one of: {', '.join(FIXTURES)}")


#: collision bits: the environment and free objects collide with everything; the gripper (housing and
#: fingers) and the held-object stand-ins collide with the environment but not with each other
ENV_BITS = 'contype="1" conaffinity="1"'
GRIPPER_BITS = 'contype="4" conaffinity="1"'
HELD_CONTYPE, HELD_CONAFFINITY = 2, 1
#: contact softness of what the robot drags over surfaces (fingertips, held objects): a stiff tilted corner
#: bounces at 50-100 Hz when dragged (chalk squeal); a softer, more damped contact slides smoothly
TOOL_SOLREF = "0.05 1.5"


def _object(spec: ObjectSpec, x: float, y: float, yaw: float, z: float = 0.0) -> str:
    geoms = "".join(
        _box(f"{spec.name}_{i}", p.half, p.pos, spec.rgba, f'mass="{p.mass:.6g}" {ENV_BITS}')
        for i, p in enumerate(spec.parts)
    )
    return (f'<body name="{spec.name}" pos="{x:.6g} {y:.6g} {z:.6g}" quat="{_fmt(_yaw_quat(yaw))}">'
            f'<freejoint name="{spec.name}"/>{geoms}</body>')


def _held_standin(spec: ObjectSpec) -> str:
    """A copy of an object inside the gripper subtree, inert until the object is grasped.

    On a grasp the cell gives it the object's pose, mass and collisions and parks the free object, so the
    FT sensor weighs the held object and feels its contacts exactly as MuJoCo computes them (its force
    sensors leave out equality-constraint forces, so a weld would not be measured)."""
    geoms = "".join(
        _box(f"held_{spec.name}_{i}", p.half, p.pos, "0 0 0 0",
             f'mass="0" contype="0" conaffinity="0" solref="{TOOL_SOLREF}"')
        for i, p in enumerate(spec.parts)
    )
    return f'<body name="held_{spec.name}" gravcomp="1">{geoms}</body>'


def _gripper(tool: ToolSpec, objects: list[str]) -> str:
    addon = ""
    if tool.addon_mass > 0:
        addon = (f'<geom name="addon" type="box" size="0.015 0.015 0.015" pos="{_fmt(tool.addon_pos)}" '
                 f'mass="{tool.addon_mass:.6g}" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>')
    fz = SENSOR_TO_TCP - 0.03  # finger geom centre: from 0.08 down to the tip at SENSOR_TO_TCP
    fingers = "".join(
        f'<body name="finger_{s}" pos="0 0 0" gravcomp="1">'
        f'<joint name="finger_{s}" type="slide" axis="{sign} 0 0" range="0 {FINGER_TRAVEL}" damping="4" '
        f'armature="0.01"/>'
        f'<geom name="finger_{s}" type="box" size="{FINGER_HALF_X} 0.011 0.03" '
        f'pos="{sign * FINGER_HALF_X:.6g} 0 {fz:.6g}" '
        f'mass="0.05" friction="0.3 0.005 0.0001" solref="{TOOL_SOLREF}" rgba="0.3 0.3 0.3 1" {GRIPPER_BITS}/></body>'
        for s, sign in (("l", -1), ("r", 1))
    )
    return (
        f'<body name="gripper" quat="{_fmt(DOWN_Q)}" gravcomp="1">'
        f'<site name="ft" size="0.01"/>'
        f'<geom name="housing" type="box" size="0.05 0.025 0.035" pos="0 0 0.04" mass="{tool.housing_mass:.6g}" '
        f'rgba="0.5 0.5 0.55 1" {GRIPPER_BITS}/>{addon}'
        f'<site name="tcp" pos="0 0 {SENSOR_TO_TCP}" size="0.005"/>{fingers}'
        + "".join(_held_standin(OBJECTS[n]) for n in objects) + "</body>"
    )


def build_xml(layout: Layout, tool: ToolSpec) -> str:
    """The MJCF text of the cell for one layout and tool."""
    fixtures = "".join(_fixture(n, *pose) for n, pose in layout.fixtures.items())
    objects = "".join(_object(OBJECTS[n], *pose) for n, pose in layout.objects.items())
    mu = layout.friction
    # the hole's liner sliders sit against its walls (static bodies are not filtered as the block's children)
    excludes = "".join(f'<exclude body1="hole_block" body2="liner_{side}"/>'
                       for side in ("px", "nx", "py", "ny") if "hole_block" in layout.fixtures)
    return f"""<mujoco model="intap_cell">
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" iterations="20" ls_iterations="8"
          tolerance="1e-7">
    <flag sleep="enable"/>
  </option>
  <default><geom friction="{mu:.4g} 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/></default>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="box" size="{_fmt(TABLE_HALF)}" pos="{TABLE_CENTRE[0]} {TABLE_CENTRE[1]} {-TABLE_HALF[2]}"
          rgba="0.75 0.7 0.6 1"/>
    <body name="flange" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <joint name="rz" type="hinge" axis="0 0 1" armature="0.002"/>
      <joint name="ry" type="hinge" axis="0 1 0" armature="0.002"/>
      <joint name="rx" type="hinge" axis="1 0 0" armature="0.002"/>
      <inertial pos="0 0 0" mass="0.4" diaginertia="0.002 0.002 0.002"/>
      {_gripper(tool, list(layout.objects))}
    </body>
    {fixtures}{objects}
  </worldbody>
  <contact><exclude body1="finger_l" body2="finger_r"/>{excludes}</contact>
  <actuator>
    <position name="x" joint="x" kp="800" kv="60"/>
    <position name="y" joint="y" kp="800" kv="60"/>
    <position name="z" joint="z" kp="800" kv="60"/>
    <position name="rz" joint="rz" kp="20" kv="0.6"/>
    <position name="ry" joint="ry" kp="20" kv="0.6"/>
    <position name="rx" joint="rx" kp="20" kv="0.6"/>
    <position name="finger_l" joint="finger_l" kp="400" kv="8" forcerange="-25 25"/>
    <position name="finger_r" joint="finger_r" kp="400" kv="8" forcerange="-25 25"/>
  </actuator>
  <sensor>
    <force name="force" site="ft"/>
    <torque name="torque" site="ft"/>
    <framepos name="tcp_p" objtype="site" objname="tcp"/>
    <framequat name="tcp_q" objtype="site" objname="tcp"/>
    <jointpos name="finger_l" joint="finger_l"/>
    <jointpos name="finger_r" joint="finger_r"/>
  </sensor>
</mujoco>"""


def build_model(layout: Layout, tool: ToolSpec) -> mujoco.MjModel:
    """Compile the cell for one layout and tool."""
    return mujoco.MjModel.from_xml_string(build_xml(layout, tool))
