"""The simulator's tools as its cell announces them on `robot/tool` (mass and centre of mass in the sensor
frame, fingers included), measured from the MuJoCo model: the tool registry's seed.

`python -m lab.tools` writes them to `services/tool_estimator/simulator_tools.json`, the data file the
tool estimator seeds a new registry with (it does not run the simulator); a test checks the file against
this measurement.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from services.sensor_sim.cell import Cell
from services.sensor_sim.model import TOOLS, UNSEEN_TOOLS, Layout
from services.tool_estimator.registry import SIMULATOR_TOOLS


def measured_simulator_tools() -> list[dict[str, Any]]:
    """`{name, mass, com}` of every simulator tool, as a cell built with it announces it."""
    out = []
    for spec in TOOLS + UNSEEN_TOOLS:
        cell = Cell(Layout(), spec)
        cell.connect()
        t = cell.tool
        cell.disconnect()
        out.append({"name": spec.name, "mass": float(t["mass"]), "com": [float(c) for c in t["com"]]})
    return out


def main() -> int:
    SIMULATOR_TOOLS.write_text(json.dumps(measured_simulator_tools(), indent=1) + "\n")
    print(f"wrote {SIMULATOR_TOOLS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
