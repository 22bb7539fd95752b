"""Task success in the simulated cell, judged from the physics while a task is executed (simulation only).

`TaskJudge(scenario, cell)` is called once per control period (`observe`) and then `verdict()`:
- stamping: the held stamp touched the ink pad, then the paper with the stamp's centre inside the marked
  paper, and the stamp is set down again (not held at the end);
- assembly: the held glue stick slid at least `MIN_SLIDE` over the marked area, the part lies on the area
  at the end (its centre inside it, not held), and the robot pressed on the part (>= `MIN_PRESS`) there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.sensor_sim import model as mdl
from services.sensor_sim.cell import Cell

MIN_SLIDE = 0.02  # m of glue-stick travel in contact with the area
MIN_PRESS = 4.0  # N pressed onto the part while it lies on the area


def _inside(xy: np.ndarray, fixture: tuple[float, float, float], half: tuple[float, ...], margin: float = 0.0) -> bool:
    x, y, yaw = fixture
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = xy[0] - x, xy[1] - y
    u, v = c * dx + s * dy, -s * dx + c * dy
    return abs(u) <= half[0] + margin and abs(v) <= half[1] + margin


@dataclass
class TaskJudge:
    """Watches a stamping or assembly execution; `verdict()` -> (success, reasons of failure)."""

    scenario: str
    cell: Cell
    inked: bool = False
    stamped: bool = False
    slid: float = 0.0
    pressed_part: bool = False
    _slide_from: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.scenario not in ("stamping", "assembly"):
            raise ValueError(f"task success is defined for stamping and assembly, not {self.scenario!r}")

    def observe(self) -> None:
        cell = self.cell
        touched = {env for _, env in cell.env_contacts()}
        fixtures = cell.layout.fixtures
        if self.scenario == "stamping":
            if cell.held == "stamp" and "ink_pad" in touched:
                self.inked = True
            if cell.held == "stamp" and self.inked and "paper" in touched:
                self.stamped |= _inside(cell.object_pose("stamp")[:2], fixtures["paper"], mdl.AREA_HALF)
            return
        tcp = cell.tcp_pose()[:3]
        if cell.held == "glue_stick" and "glue_area" in touched:
            if self._slide_from is not None:
                self.slid += float(np.linalg.norm(tcp[:2] - self._slide_from[:2]))
            self._slide_from = tcp
        else:
            self._slide_from = None
        on_part = any(env.startswith("part_") for env in touched)
        if cell.held is None and on_part and self._part_on_area():
            self.pressed_part |= float(np.linalg.norm(cell.contact_wrench()[:3])) >= MIN_PRESS

    def _part_on_area(self) -> bool:
        pose = self.cell.object_pose("part")
        return pose[2] < 0.01 and _inside(pose[:2], self.cell.layout.fixtures["glue_area"], mdl.AREA_HALF)

    def verdict(self) -> tuple[bool, list[str]]:
        why: list[str] = []
        if self.scenario == "stamping":
            if not self.inked:
                why.append("the stamp never touched the ink pad")
            if not self.stamped:
                why.append("the inked stamp never touched the paper inside the mark")
            if self.cell.held is not None:
                why.append(f"still holding {self.cell.held}")
        else:
            if self.slid < MIN_SLIDE:
                why.append(f"the glue stick slid {self.slid * 100:.1f} cm over the area (< {MIN_SLIDE * 100:g} cm)")
            if self.cell.held is not None or not self._part_on_area():
                why.append("the part does not lie on the marked area")
            if not self.pressed_part:
                why.append("the part on the area was never pressed")
        return not why, why
