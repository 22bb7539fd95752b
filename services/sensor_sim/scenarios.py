"""The scenarios the simulated teacher demonstrates: layouts (randomised per demonstration) and skill plans.

- `stamping`: pick the stamp, press it into the ink pad, press it onto the marked paper, place it back
  (thesis section 5.3); `stamping-incorrect`: the stamp is placed back right after the ink pad.
- `assembly`: pick the glue stick, slide it over the marked area, place it back, pick the second part,
  place it on the marked area, press down on it; `assembly-incorrect`: the part is not taken, the robot
  presses on the surface.
- `thesis-sequence`: thesis fig. 3.2/3.3: Move, Peg-in-hole, Place, Move, Close-gripper, Move, Press,
  Slide (without breaking contact), Move, User, Move (starts holding the peg).
- `random`: a random order of task blocks that together cover every skill.

`CALIBRATE` is no demonstration and so not in `SCENARIOS` (which data sets and the GUI draw from): the
person holds the tool still in a few orientations, level and tilted 25-35 degrees both ways about two
axes, for the tool estimator's calibration motion (`intap tool calibrate --sim`); the teach pedal stays up.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.sensor_sim import model as mdl
from services.sensor_sim.teacher import CALIBRATION_POSE, Step
from shared import skills as sk


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    build: Callable[[np.random.Generator], tuple[mdl.Layout, list[Step]]]


def _jit(rng: np.random.Generator, x: float, y: float, d: float = 0.025,
         yaw: float = 0.3) -> tuple[float, float, float]:
    """A nominal spot moved by up to d and turned by up to yaw."""
    return (float(x + rng.uniform(-d, d)), float(y + rng.uniform(-d, d)), float(rng.uniform(-yaw, yaw)))


def _friction(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.35, 0.9))


def _mirror(rng: np.random.Generator) -> float:
    """Half of the layouts are mirrored left/right, so no skill is tied to one side of the table."""
    return -1.0 if rng.random() < 0.5 else 1.0


def _stamping(correct: bool) -> Callable[[np.random.Generator], tuple[mdl.Layout, list[Step]]]:
    def build(rng: np.random.Generator) -> tuple[mdl.Layout, list[Step]]:
        s = _mirror(rng)
        stamp = _jit(rng, 0.34, -0.16 * s)
        layout = mdl.Layout(objects={"stamp": stamp},
                            fixtures={"ink_pad": _jit(rng, 0.47, 0.0, yaw=0.2),
                                      "paper": _jit(rng, 0.38, 0.19 * s, yaw=0.2)},
                            friction=_friction(rng))
        plan = [Step(sk.PICK, "stamp"), Step(sk.PRESS, "ink_pad")]
        if correct:
            plan.append(Step(sk.PRESS, "paper", at=(layout.fixtures["paper"][0] + rng.uniform(-0.02, 0.02),
                                                    layout.fixtures["paper"][1] + rng.uniform(-0.015, 0.015))))
        plan.append(Step(sk.PLACE, "stamp", at=stamp))
        return layout, plan
    return build


def _assembly(correct: bool) -> Callable[[np.random.Generator], tuple[mdl.Layout, list[Step]]]:
    def build(rng: np.random.Generator) -> tuple[mdl.Layout, list[Step]]:
        s = _mirror(rng)
        glue = _jit(rng, 0.33, -0.2 * s)
        area = _jit(rng, 0.50, 0.0, yaw=0.0)
        layout = mdl.Layout(objects={"glue_stick": glue, "part": _jit(rng, 0.33, 0.2 * s)},
                            fixtures={"glue_area": area}, friction=_friction(rng))
        a = rng.uniform(0, math.pi)
        half = rng.uniform(0.03, 0.05)
        start = (area[0] - half * math.cos(a), area[1] - half * math.sin(a))
        end = (area[0] + half * math.cos(a), area[1] + half * math.sin(a))
        plan = [Step(sk.PICK, "glue_stick"), Step(sk.SLIDE, "glue_area", at=start, extra={"to": end}),
                Step(sk.PLACE, "glue_stick", at=glue)]
        if correct:
            plan += [Step(sk.PICK, "part"),
                     Step(sk.PLACE, "part", at=(area[0], area[1], float(rng.uniform(-0.2, 0.2))), forceful=False,
                          extra={"on": "glue_area"}),
                     Step(sk.PRESS, "part")]
        else:
            plan.append(Step(sk.PRESS, "glue_area"))
        return layout, plan
    return build


def _thesis_sequence(rng: np.random.Generator) -> tuple[mdl.Layout, list[Step]]:
    s = _mirror(rng)
    layout = mdl.Layout(objects={"peg": (0.3, 0.3 * s, 0.0)},
                        fixtures={"hole_block": _jit(rng, 0.42, -0.13 * s, yaw=0.25)},
                        friction=_friction(rng), held="peg")
    spot = (0.48 + rng.uniform(-0.03, 0.03), 0.12 * s + rng.uniform(-0.03, 0.03))
    a = rng.uniform(0, 2 * math.pi)
    length = rng.uniform(0.06, 0.12)
    plan = [Step(sk.PEG_IN_HOLE, "hole_block"), Step(sk.PLACE), Step(sk.CLOSE_GRIPPER),
            Step(sk.PRESS, at=spot, then_slide=True,
                 extra={"slide_to": (spot[0] + length * math.cos(a), spot[1] + length * math.sin(a))}),
            Step(sk.USER)]
    return layout, plan


#: free table spots of the random layout (away from its fixtures and objects); y of the last one mirrored
_RANDOM_SPOTS = ((0.42, 0.0), (0.30, 0.0), (0.56, 0.0), (0.42, -0.16))


def _random(rng: np.random.Generator) -> tuple[mdl.Layout, list[Step]]:
    s = _mirror(rng)
    block = _jit(rng, 0.30, 0.16 * s)
    layout = mdl.Layout(objects={"block": block, "peg": _jit(rng, 0.30, -0.16 * s)},
                        fixtures={"hole_block": _jit(rng, 0.54, -0.16 * s, yaw=0.25),
                                  "disc": _jit(rng, 0.55, 0.17 * s, d=0.02, yaw=0.0)},
                        friction=_friction(rng))

    free = [int(i) for i in rng.permutation(len(_RANDOM_SPOTS))]

    def spot() -> tuple[float, float]:
        """A table spot no other step of this plan uses (so nothing is pressed onto a set-down block)."""
        x, y = _RANDOM_SPOTS[free.pop()]
        return float(x + rng.uniform(-0.02, 0.02)), float(s * y + rng.uniform(-0.02, 0.02))

    def slide_from(p: tuple[float, float]) -> dict[str, tuple[float, float]]:
        a, length = rng.uniform(0, 2 * math.pi), rng.uniform(0.04, 0.07)
        return {"to": (p[0] + length * math.cos(a), p[1] + length * math.sin(a))}

    def contact_step(kind: str) -> Step:
        if kind == sk.CONTOUR:
            return Step(sk.CONTOUR, "disc")
        p = spot()
        if kind == sk.SLIDE:
            return Step(sk.SLIDE, at=p, extra=slide_from(p))
        if kind == "press_slide":
            return Step(sk.PRESS, at=p, then_slide=True, extra={"slide_to": slide_from(p)["to"]})
        return Step(kind, at=p)

    # with the gripper closed: Press, Slide and Contour (in any order, maybe a Press straight into a Slide)
    closed_kinds = [sk.PRESS, sk.SLIDE, sk.CONTOUR]
    if rng.random() < 0.4:
        closed_kinds[:2] = ["press_slide"]
    rng.shuffle(closed_kinds)
    closed = [Step(sk.CLOSE_GRIPPER), *(contact_step(k) for k in closed_kinds), Step(sk.OPEN_GRIPPER)]
    # carrying the block: perhaps press or slide it on the table, then set it down somewhere else
    carry = [Step(sk.PICK, "block")]
    carry += [contact_step(str(rng.choice([sk.PRESS, sk.SLIDE]))) for _ in range(int(rng.integers(0, 2)))]
    dest = spot()
    carry.append(Step(sk.PLACE, "block", at=(dest[0], dest[1], float(rng.uniform(-0.4, 0.4)))))
    peg = [Step(sk.PICK, "peg"), Step(sk.PEG_IN_HOLE, "hole_block"), Step(sk.PLACE)]
    blocks = [closed, carry, peg]
    order = rng.permutation(len(blocks))
    plan: list[Step] = []
    for i in order:
        plan += blocks[int(i)]
    for _ in range(int(rng.integers(1, 3))):
        plan.insert(int(rng.integers(0, len(plan) + 1)), Step(sk.USER))
    return layout, plan


def _calibrate(rng: np.random.Generator) -> tuple[mdl.Layout, list[Step]]:
    """Still poses for the tool calibration: level, then tilted both ways about x and about y (turned
    yaws in between), each held about a second."""
    def tilt() -> float:
        return math.radians(float(rng.uniform(25.0, 35.0)))

    poses = [(0.0, 0.0), (tilt(), 0.0), (-tilt(), 0.0), (0.0, tilt()), (0.0, -tilt()),
             (0.7 * tilt(), 0.7 * tilt())]
    plan = [Step(CALIBRATION_POSE, extra={"tilt_x": tx, "tilt_y": ty, "yaw": float(rng.uniform(-0.5, 0.5)),
                                          "hold": float(rng.uniform(1.0, 1.4))}) for tx, ty in poses]
    return mdl.Layout(), plan


SCENARIOS: dict[str, Scenario] = {
    s.name: s for s in (
        Scenario("stamping", "pick stamp, press into ink pad, press on paper, place back", _stamping(True)),
        Scenario("stamping-incorrect", "pick stamp, press into ink pad, place back", _stamping(False)),
        Scenario("assembly", "pick glue, slide on area, place back, pick part, place on area, press on it",
                 _assembly(True)),
        Scenario("assembly-incorrect", "pick glue, slide on area, place back, press on the bare area",
                 _assembly(False)),
        Scenario("thesis-sequence", "thesis fig. 3.2: peg-in-hole, place, close, press+slide, user",
                 _thesis_sequence),
        Scenario("random", "a random sequence covering every skill", _random),
    )
}


def scenario(name: str) -> Scenario:
    """The scenario of that name, or a ValueError listing the known ones."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; expected one of: {', '.join(SCENARIOS)}") from None


#: the tool calibration motion (not a demonstration; `sim/teacher` takes it by its name)
CALIBRATE = Scenario("calibrate", "no demonstration: the tool held still in six orientations (tool calibration)",
                     _calibrate)
