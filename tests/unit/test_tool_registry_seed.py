"""The tool registry's seed (services/tool_estimator/simulator_tools.json) is what the simulator announces:
the tool estimator reads the file and does not run the simulator, so a change of a simulated tool must be
written there (`python -m lab.tools`)."""

from __future__ import annotations

import json

from lab.tools import measured_simulator_tools
from services.tool_estimator.registry import SIMULATOR_TOOLS, load_registry, simulator_tools


def test_the_seed_file_is_what_the_simulator_announces() -> None:
    assert json.loads(SIMULATOR_TOOLS.read_text()) == measured_simulator_tools(), \
        f"{SIMULATOR_TOOLS} is out of date with the simulator: run `python -m lab.tools`"


def test_a_missing_registry_is_seeded_with_the_simulator_tools(tmp_path) -> None:
    path = tmp_path / "tools.json"
    got = load_registry(path)
    assert path.is_file() and got == simulator_tools()
    assert [t.name for t in got] == [t["name"] for t in measured_simulator_tools()]
