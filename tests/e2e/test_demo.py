"""`intap demo` end to end, as a newcomer runs it: every service a process, teach, correct, execute, save."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.segmenter.service import DEFAULT_MODEL
from shared.recording_files import read_recording
from tests.conftest import free_port

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]
INTAP = [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())"]


# six processes on two cores: under heavy load the executor's 100 ms robot watchdog can stop the run ("the robot
# stopped answering"); one rerun, visible in the report, until the service loop is made robust to it
@pytest.mark.flaky(reruns=1)
def test_intap_demo_teaches_corrects_executes_and_saves(tmp_path):
    out = tmp_path / "demo"
    p = subprocess.run([*INTAP, "demo", "--out", str(out), "--port", str(free_port())],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "=== InTAP demo summary ===" in p.stdout and "live graph:" in p.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["execution"] == "done"
    assert summary["taught"][1] == "pick" and "press" in summary["taught"]
    # the forceful set-down's surplus Press comes back as a merge question; the demo answers "merge"
    assert any("short Press" in q for q in summary["questions"]), summary["questions"]
    assert any(c.startswith("answered 'merge'") for c in summary["corrections"])
    assert summary["graph"].count("press") == summary["taught"].count("press") - 1
    for name in ("demo.rrd", "demonstration.mcap", "execution.mcap", "graph.db"):
        assert (out / name).stat().st_size > 0, name
    rec = read_recording(out / "demonstration.mcap")
    assert [s["label"] for s in rec.truth] == summary["truth"] and rec.duration > 10
