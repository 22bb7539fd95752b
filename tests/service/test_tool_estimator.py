"""The live tool estimator: its core on simulated streams (the calibration motion within the goal, a tool
swapped between demonstrations), and the service in the cell over a real Zenoh router with the real
simulator (the change of tool after a Pick and a Place, calibration and naming of an unknown tool, the
cross-check when the cell announces its own tool, a clean exit)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import pytest

from lab.tool_offline import replay, simulate_calibration
from services.sensor_sim.service import SimService
from services.sensor_sim.simulate import simulate
from services.tool_estimator.core import EstimatorConfig, LiveToolEstimator
from services.tool_estimator.registry import UNKNOWN, load_registry, save_registry, simulator_tools
from services.tool_estimator.service import ToolEstimatorService
from shared import keys, schema
from shared.recording import Recording
from shared.service import RemoteError, alive_services, call
from shared.session import open_session
from tests.conftest import serving

REGISTRY = [t for t in simulator_tools() if t.name in ("gripper", "gripper+camera", "light-gripper")]


def _truth(rec: Recording) -> dict[str, Any]:
    return sorted(rec.tools, key=lambda x: x[0])[-1][1]


def _within_goal(m: dict[str, Any], truth: dict[str, Any]) -> bool:
    return abs(m["mass"] / truth["mass"] - 1) < 0.03 and np.linalg.norm(np.subtract(m["com"], truth["com"])) < 0.005


@pytest.mark.slow
@pytest.mark.parametrize("tool", ["gripper", "gripper+adapter", "gripper+tool-changer"])
def test_calibration_motion_gives_an_estimate_within_the_goal(tool: str) -> None:
    rec = simulate_calibration(seed=2, tool=tool)
    est = LiveToolEstimator(REGISTRY)
    replay(est, rec, calibrate_at=float(rec.ft_t[0]))
    assert est.calibration is not None and est.calibration.fit is not None, est.calibration.last_error
    r = est.calibration_result()
    truth = _truth(rec)
    assert _within_goal(r, truth), (r, truth)
    assert abs(r["mass"] - truth["mass"]) < 5 * r["mass_std"] + 0.002  # the uncertainty is honest
    assert r["name"] == (tool if tool in {t.name for t in REGISTRY} else UNKNOWN)
    assert est.summary()["bias_prior"] == "calibrated"


@pytest.mark.slow
def test_still_poses_without_tilts_do_not_calibrate() -> None:
    rec = simulate("stamping", 0, tool="gripper")  # ordinary demonstration: tilts of a few degrees only
    est = LiveToolEstimator(REGISTRY)
    replay(est, rec, calibrate_at=float(rec.ft_t[0]))
    assert est.calibration.fit is None
    with pytest.raises(ValueError, match="no calibration"):
        est.calibration_result()


@pytest.mark.slow
def test_live_estimate_follows_pick_and_place_of_a_tool() -> None:
    """The stamp picked (an unknown payload) and placed back, estimated causally as the service does."""
    rec = simulate("stamping", 0, tool="gripper")
    msgs = replay(LiveToolEstimator(REGISTRY), rec)
    truth = sorted(rec.tools, key=lambda x: x[0])
    names = [m["name"] for m in msgs]
    assert names[0] == "gripper" and UNKNOWN in names and names[-1] == "gripper"
    changes = sorted({m["t"] for m in msgs})
    assert len(changes) == 3
    for t_est, (t_true, _) in zip(changes[1:], truth[1:], strict=True):
        assert abs(t_est - t_true) < 0.1
    held = [m for m in msgs if m["name"] == UNKNOWN][-1]
    assert abs(held["mass"] / truth[1][1]["mass"] - 1) < 0.03
    assert all(m["source"] == "estimated" and len(m["com_std"]) == 3 for m in msgs)


def _chain(parts: list[Recording]) -> tuple[Recording, list[float]]:
    """Recordings one after the other on one clock (the tool swapped in between), and their start times."""
    starts, streams, states = [], {"ft": [], "pose": [], "grip": []}, []
    for i, r in enumerate(parts):
        shift = 0.0 if i == 0 else float(streams["ft"][-1][0][-1] - r.ft_t[0]) + 0.002
        starts.append(float(r.ft_t[0]) + shift)
        for name in streams:
            streams[name].append((getattr(r, f"{name}_t") + shift, getattr(r, name)))
        states += [(t + shift, {**m, "t": t + shift}) for t, m in r.states]
        if r.states:
            end = float(r.ft_t[-1]) + shift
            states.append((end, {"t": end, "recording": False, "demo_id": "x"}))
    arrays = [np.concatenate([x[j] for x in streams[name]]) for name in ("ft", "pose", "grip") for j in (0, 1)]
    return Recording(*arrays, states=states), starts


@pytest.mark.slow
@pytest.mark.parametrize("keep", [300, 6])  # 6: a span forgets its middle windows (a long idle time)
def test_tools_swapped_between_demonstrations_are_found_without_a_gripper_event(keep: int) -> None:
    parts = [simulate_calibration(1, "gripper"), simulate_calibration(3, "gripper+camera"),
             simulate_calibration(5, "gripper+tool-changer")]
    rec, starts = _chain(parts)
    est = LiveToolEstimator(REGISTRY, config=EstimatorConfig(max_span_windows=keep))
    msgs = replay(est, rec)
    firsts = [next(m for m in msgs if m["t"] >= s - 1e-9) for s in starts]
    assert [m["name"] for m in firsts] == ["gripper", "gripper+camera", UNKNOWN]
    assert est.counters["changes"] == 2
    for m, s in zip(firsts[1:], starts[1:], strict=True):
        assert 0 <= m["t"] - s < 1.5  # found at the first still moments of the new tool
    assert abs(msgs[-1]["mass"] / parts[-1].tools[-1][1]["mass"] - 1) < 0.03


@pytest.mark.slow
def test_a_demonstration_started_right_after_a_tool_swap_gets_its_own_payload() -> None:
    """The tool swapped just before the pedal (no still moment in between) and no gripper event until the
    Pick: the demonstration's start is where the payload may change."""
    a, b = simulate("stamping", 0, tool="gripper"), simulate("stamping", 1, tool="gripper+camera")
    rec, starts = _chain([a, b])
    # no grace at the start: only the demonstration's start tells the payload may have changed
    msgs = replay(LiveToolEstimator(REGISTRY, config=EstimatorConfig(start_grace_s=0.0)), rec)
    truth = sorted(b.tools, key=lambda x: x[0])[0][1]
    first = next(m for m in msgs if m["t"] >= starts[1] - 0.05)
    assert abs(first["t"] - starts[1]) < 0.05  # from the start of the demonstration on
    assert first["name"] == "gripper+camera" and abs(first["mass"] / truth["mass"] - 1) < 0.03


# ----- the service in the cell ------------------------------------------------------------------------

class Tools:
    """Collects `robot/tool` messages."""

    def __init__(self, session: Any) -> None:
        self.got: list[dict[str, Any]] = []
        self.sub = session.declare_subscriber(keys.ROBOT_TOOL, lambda s: self.got.append(
            schema.decode(keys.ROBOT_TOOL, s.payload.to_bytes())))

    def wait(self, pred: Any, timeout: float) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = [m for m in list(self.got) if pred(m)]
            if hit:
                return hit[-1]
            time.sleep(0.05)
        raise AssertionError(f"no robot/tool message as expected within {timeout} s; got {self.got[-5:]}")


@pytest.fixture
def registry_path(tmp_path):
    return save_registry(REGISTRY, tmp_path / "tools.json")


@pytest.mark.slow
def test_change_of_tool_in_the_cell(zsettings, registry_path):
    """gripper -> unknown (the stamp picked) -> gripper (placed back), on robot/tool from the estimator only."""
    sim = SimService(zsettings, speed=4.0, tool_info=False)
    with serving(sim, ToolEstimatorService(zsettings, registry_path)), open_session(zsettings) as s:
        tools = Tools(s)
        reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 0, "tool": "gripper"}, timeout=120)
        truth = {seg["label"]: seg for seg in reply["truth"]}
        time.sleep(1.0)
        got = list(tools.got)
        assert got and all(m["source"] == "estimated" for m in got), "the cell announces nothing itself"
        names = [m["name"] for m in got]
        assert "gripper" in names and UNKNOWN in names and names[-1] == "gripper"
        held = [m for m in got if m["name"] == UNKNOWN][-1]
        assert abs(held["t"] - truth["pick"]["t_end"]) < 0.1  # holds from where the fingers closed
        assert 0.98 < held["mass"] / 1.02 < 1.02  # gripper 0.85 kg + stamp 0.17 kg
        assert abs(got[-1]["t"] - truth["place"]["t_start"]) < 0.15  # dropped where the fingers opened
        h = call(s, keys.service_health("tool-estimator"))
        assert h["mode"] == "publish" and h["tool"]["name"] == "gripper"


@pytest.mark.slow
def test_one_robot_ft_sample_at_t_1e9_is_rejected_and_the_estimate_goes_on(zsettings, registry_path):
    """One outlier on robot/ft (t = 1e9) early in the demonstration: rejected and counted (`shared.clock`); the
    estimator still finds the stamp picked up."""
    sim = SimService(zsettings, speed=4.0, tool_info=False)
    with serving(sim, ToolEstimatorService(zsettings, registry_path)), open_session(zsettings) as s:
        tools = Tools(s)
        seen: list[float] = []
        sub = s.declare_subscriber(keys.ROBOT_FT, lambda x: seen.append(1.0))
        publisher = s.declare_publisher(keys.ROBOT_FT)
        teaching = threading.Thread(target=lambda: call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 0,
                                                                              "tool": "gripper"}, timeout=120))
        teaching.start()
        while len(seen) < 1000 and teaching.is_alive():
            time.sleep(0.01)
        publisher.put(schema.encode(keys.ROBOT_FT, {"t": 1e9, "f": [0.0, 0.0, 0.0], "tau": [0.0, 0.0, 0.0]}))
        teaching.join(150)
        time.sleep(1.0)
        names = [m["name"] for m in tools.got]
        counters = call(s, keys.service_health("tool-estimator"))["counters"]
        publisher.undeclare()
        sub.undeclare()
    assert UNKNOWN in names and names[-1] == "gripper", names
    assert counters["rejected.robot/ft.time_ahead"] == 1 and "clock_restarts" not in counters, counters


@pytest.mark.slow
def test_calibration_and_naming_of_an_unknown_tool_in_the_cell(zsettings, registry_path):
    sim = SimService(zsettings, speed=4.0, tool_info=False)
    with serving(sim, ToolEstimatorService(zsettings, registry_path)), open_session(zsettings) as s:
        tools = Tools(s)
        tools.wait(lambda m: m["name"] == "gripper", 20)  # the idle cell's tool, recognised
        with pytest.raises(RemoteError, match="already known"):
            call(s, keys.TOOL_NAME, {"name": "mine"})
        out: dict[str, Any] = {}
        th = threading.Thread(target=lambda: out.update(call(s, keys.TOOL_CALIBRATE, {"timeout_s": 60}, timeout=70)))
        th.start()
        time.sleep(0.3)
        call(s, keys.SIM_TEACHER, {"scenario": "calibrate", "seed": 4, "tool": "gripper+tool-changer"}, timeout=90)
        th.join(75)
        truth = sim.runner.cell.tool
        assert out and _within_goal(out, truth), (out, truth)
        assert out["name"] == UNKNOWN and len(out["bias"]) == 6
        with pytest.raises(RemoteError, match="already has a tool"):
            call(s, keys.TOOL_NAME, {"name": "gripper"})
        reply = call(s, keys.TOOL_NAME, {"name": "tool-changer"})
        assert reply["ok"] and reply["tool"]["name"] == "tool-changer"
        assert tools.wait(lambda m: m["name"] == "tool-changer", 5)["mass"] == reply["tool"]["mass"]
        assert "tool-changer" in [t.name for t in load_registry(registry_path)]
        with pytest.raises(RemoteError, match="already known"):
            call(s, keys.TOOL_NAME, {"name": "again"})
        with pytest.raises(RemoteError, match="timeout_s"):
            call(s, keys.TOOL_CALIBRATE, {"timeout_s": -1})
        current = call(s, keys.TOOL_CURRENT)
        assert current["tool"]["name"] == "tool-changer" and current["calibration"]["done"]


@pytest.mark.slow
def test_cross_check_when_the_cell_announces_its_tool(zsettings, registry_path):
    with serving(SimService(zsettings, speed=4.0), ToolEstimatorService(zsettings, registry_path)), \
            open_session(zsettings) as s:
        tools = Tools(s)
        end = time.monotonic() + 20
        while time.monotonic() < end and "tool" not in call(s, keys.TOOL_CURRENT):
            time.sleep(0.2)
        time.sleep(1.5)
        current = call(s, keys.TOOL_CURRENT)
        assert current["mode"] == "cross-check" and current["announced"]["name"] == "gripper"
        assert current["tool"]["name"] == "gripper" and current["agreement"] < 4.3
        assert tools.got and not [m for m in tools.got if m.get("source") == "estimated"], "one publisher only"


@pytest.mark.slow
def test_service_runs_as_a_module_and_exits_cleanly(router, registry_path):
    proc = subprocess.Popen([sys.executable, "-m", "services.tool_estimator", "--connect", router,
                             "--namespace", "intap/test", "--registry", str(registry_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        from shared.session import SessionSettings
        with open_session(SessionSettings(mode="client", connect=[router], namespace="intap/test")) as s:
            end = time.monotonic() + 20
            while "tool-estimator" not in alive_services(s) and time.monotonic() < end:
                time.sleep(0.2)
            assert "tool-estimator" in alive_services(s)
            h = call(s, keys.service_health("tool-estimator"))
            assert h["mode"] == "listening" and "tool" not in h  # just up: no robot, no estimate yet
        proc.send_signal(signal.SIGINT)
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_bad_registry_is_a_clear_error(tmp_path):
    p = tmp_path / "tools.json"
    p.write_text(json.dumps([{"name": "x", "mass": "heavy", "com": [0, 0, 0]}]))
    proc = subprocess.run([sys.executable, "-m", "services.tool_estimator", "--registry", str(p)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "entry 0" in proc.stderr and "Traceback" not in proc.stderr
