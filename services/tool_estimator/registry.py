"""The registry of known tools (a JSON file), recognising an estimated payload among them, and the
`robot/tool` payload of an estimate.

File: `$INTAP_DATA/tools.json` (INTAP_DATA defaulting to ~/.local/share/intap), a list of
`{name, mass, com}`; a missing file is seeded with the simulator's tools (`sensor_sim.model.TOOLS` and
`UNSEEN_TOOLS`, gripper fingers included, as the simulator announces them on `robot/tool`): the data file
`simulator_tools.json` beside this module, which `python -m lab.tools` writes from the simulator and a
test compares with it.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.tool_estimator.estimation import LoadEstimate, ToolSpan
from shared import keys
from shared.schema import validate

log = logging.getLogger(__name__)

#: model error added to the estimate's own uncertainty in the distance (kg, m): a tool "is" a registry
#: entry when it matches within a few of these
MASS_TOLERANCE = 0.01
COM_TOLERANCE = 0.003
#: recognised when the Mahalanobis-like distance is below this (chi-square, 4 degrees of freedom,
#: p = 0.001: sqrt(18.47)); "unknown" otherwise
MAX_DISTANCE = 4.3
UNKNOWN = "unknown"


@dataclass(frozen=True)
class RegisteredTool:
    name: str
    mass: float  # kg
    com: tuple[float, float, float]  # m, sensor frame


@dataclass(frozen=True)
class Recognition:
    name: str  # a registry name, or UNKNOWN
    distance: float  # to the nearest registry tool (inf with an empty registry)
    nearest: str | None


def default_path(env: Mapping[str, str] | None = None) -> Path:
    """`$INTAP_DATA/tools.json`, INTAP_DATA defaulting to ~/.local/share/intap."""
    env = os.environ if env is None else env
    return Path(env.get("INTAP_DATA") or Path.home() / ".local/share/intap") / "tools.json"


#: the simulator's tools as its cell announces them (written by `python -m lab.tools`)
SIMULATOR_TOOLS = Path(__file__).with_name("simulator_tools.json")


def simulator_tools() -> list[RegisteredTool]:
    """The simulator's tools as the cell announces them (housing, add-on and fingers)."""
    return _parse(json.loads(SIMULATOR_TOOLS.read_text()), str(SIMULATOR_TOOLS))


def _parse(entries: Any, source: str) -> list[RegisteredTool]:
    if not isinstance(entries, list):
        raise ValueError(f"{source}: expected a list of {{name, mass, com}}")
    out = []
    for i, e in enumerate(entries):
        try:
            name, mass, com = str(e["name"]), float(e["mass"]), tuple(float(c) for c in e["com"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: entry {i} needs name, mass and com [x, y, z] ({err})") from None
        if len(com) != 3 or not (np.isfinite(mass) and mass > 0 and np.all(np.isfinite(com))):
            raise ValueError(f"{source}: entry {i} ({name!r}) needs a positive mass and a finite com of 3")
        out.append(RegisteredTool(name, mass, com))  # type: ignore[arg-type]
    return out


def load_registry(path: Path | None = None) -> list[RegisteredTool]:
    """The registry at `path` (default `default_path()`); seeded with the simulator's tools if missing."""
    path = default_path() if path is None else Path(path)
    if not path.exists():
        tools = simulator_tools()
        save_registry(tools, path)
        log.info("tool registry %s seeded with %d simulator tools", path, len(tools))
        return tools
    try:
        entries = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    return _parse(entries, str(path))


def save_registry(tools: Sequence[RegisteredTool], path: Path | None = None) -> Path:
    path = default_path() if path is None else Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps([{"name": t.name, "mass": t.mass, "com": list(t.com)} for t in tools], indent=1))
    tmp.replace(path)
    return path


def distance(load: LoadEstimate, tool: RegisteredTool) -> float:
    """Mahalanobis-like distance: the norm of the mass and com differences, each over the estimate's
    std combined with a tolerance (diagonal covariance)."""
    s_m = np.hypot(load.mass_std, MASS_TOLERANCE)
    s_c = np.hypot(load.com_std, COM_TOLERANCE)
    z = np.concatenate([[(load.mass - tool.mass) / s_m], (load.com - np.asarray(tool.com)) / s_c])
    return float(np.sqrt(np.sum(z**2)))


def recognise(load: LoadEstimate, registry: Sequence[RegisteredTool]) -> Recognition:
    """The registry tool nearest to the estimate, or UNKNOWN when none is within `MAX_DISTANCE`."""
    if not registry:
        return Recognition(UNKNOWN, float("inf"), None)
    d = [distance(load, t) for t in registry]
    i = int(np.argmin(d))
    return Recognition(registry[i].name if d[i] < MAX_DISTANCE else UNKNOWN, d[i], registry[i].name)


def add_tool(registry: Sequence[RegisteredTool], name: str, load: LoadEstimate) -> list[RegisteredTool]:
    """The registry with the estimated tool added under `name` (the person named it); ValueError if taken."""
    name = name.strip()
    if not name or name == UNKNOWN:
        raise ValueError(f"a tool needs a name other than {UNKNOWN!r}")
    if any(t.name == name for t in registry):
        raise ValueError(f"the registry already has a tool called {name!r}")
    return [*registry, RegisteredTool(name, round(float(load.mass), 4),
                                      tuple(round(float(c), 5) for c in load.com))]  # type: ignore[arg-type]


def tool_message(load: LoadEstimate, name: str, t: float | None = None,
                 source: str = "estimated") -> dict[str, Any]:
    """The `robot/tool` payload of an estimate, with its uncertainty (validated against the schema)."""
    msg: dict[str, Any] = {"name": name, "mass": round(float(load.mass), 5),
                           "com": [round(float(c), 6) for c in load.com],
                           "mass_std": round(float(load.mass_std), 6),
                           "com_std": [round(float(c), 6) for c in load.com_std], "source": source}
    if t is not None:
        msg["t"] = float(t)
    return validate(keys.ROBOT_TOOL, msg)


def announcements(spans: Sequence[ToolSpan], registry: Sequence[RegisteredTool]) -> list[tuple[float, dict[str, Any]]]:
    """`robot/tool` messages for the stretches of constant payload: the estimate, named after the
    recognised registry tool (or UNKNOWN), at each stretch's start (a gripper event's end)."""
    out = []
    for s in spans:
        msg = tool_message(s.load, recognise(s.load, registry).name, s.t_start)
        out.append((s.t_start, msg))
    return out
