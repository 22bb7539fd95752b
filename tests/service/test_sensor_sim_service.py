"""The simulated cell as a live service over a real Zenoh router: streams, pedals, teacher, bad commands, exit."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import RemoteError, alive_services, call
from shared.session import open_session
from tests.conftest import serving

pytestmark = pytest.mark.slow

SERVICE_CMD = [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())"]


@pytest.fixture
def sim(zsettings):
    with serving(SimService(zsettings, speed=4.0)) as (svc,):
        yield svc


class Collector:
    def __init__(self, session: Any, keys_: list[str]) -> None:
        self.got: dict[str, list[dict[str, Any]]] = {k: [] for k in keys_}
        self.subs = [session.declare_subscriber(k, lambda s, k=k: self.got[k].append(
            schema.decode(k, s.payload.to_bytes()))) for k in keys_]


def test_streams_published_and_valid(sim, zsettings):
    with open_session(zsettings) as s:
        c = Collector(s, [keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL])
        time.sleep(1.5)
        ft = c.got[keys.ROBOT_FT]
        # 1.5 s wall at speed 4 is ~6 s of sim time at 500 Hz; allow for start-up
        assert len(ft) > 1000
        ts = [m["t"] for m in ft]
        assert ts == sorted(ts) and len(set(ts)) == len(ts)
        assert len(c.got[keys.ROBOT_POSE]) > 400 and len(c.got[keys.ROBOT_GRIPPER]) > 150
        assert c.got[keys.ROBOT_TOOL], "the tool is announced periodically for late joiners"


def test_pedal_starts_and_stops_recording(sim, zsettings):
    with open_session(zsettings) as s:
        c = Collector(s, [keys.TEACH_STATE])
        time.sleep(0.3)
        s.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": 1.0, "pedal": "teach"}))
        time.sleep(0.5)
        s.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": 2.0, "pedal": "teach"}))
        time.sleep(0.5)
        flips = [m["recording"] for m in c.got[keys.TEACH_STATE]]
        assert True in flips and flips[-1] is False
        assert call(s, keys.service_health("sim"))["recording"] is False


def test_bad_robot_cmd_rejected_and_counted(sim, zsettings):
    with open_session(zsettings) as s:
        time.sleep(0.3)
        now = call(s, keys.service_health("sim"))["sim_time"]
        s.put(keys.ROBOT_CMD, schema.pack({"t": now, "p": [0.4, 0, float("nan")], "q": [1, 0, 0, 0]}))
        s.put(keys.ROBOT_CMD, schema.pack({"t": now, "p": [0.4, 0, 0.3], "q": [1, 0, 0, 0], "gripper": "wiggle"}))
        s.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, {"t": now, "p": [5.0, 0, 0.3], "q": [1, 0, 0, 0]}))
        time.sleep(0.5)
        h = call(s, keys.service_health("sim"))
        assert h["counters"].get("rejected.robot/cmd", 0) == 2
        assert h["counters"].get("refused.robot/cmd.workspace", 0) == 1
        assert "outside the workspace" in h["last_refusal"]
        t0 = h["sim_time"]
        time.sleep(0.3)
        assert call(s, keys.service_health("sim"))["sim_time"] > t0, "the simulation keeps running"


def test_teacher_query_demonstrates_and_replies(zsettings):
    svc = SimService(zsettings, speed=50.0)
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False})
    th.start()
    assert svc.wait_ready()
    try:
        with open_session(zsettings) as s:
            c = Collector(s, [keys.SIM_TRUTH, keys.TEACH_STATE])
            with pytest.raises(RemoteError) as e:
                call(s, keys.SIM_TEACHER, {"scenario": "juggling"})
            assert e.value.code == "unknown_scenario"
            with pytest.raises(RemoteError) as e:
                call(s, keys.SIM_TEACHER, {"scenario": "stamping", "speeed": 1.0})
            assert e.value.code == "bad_request"
            reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 1}, timeout=120)
            labels = [seg["label"] for seg in reply["truth"]]
            assert labels[0] == "move" and "pick" in labels and "place" in labels and "press" in labels
            time.sleep(0.3)
            assert [m["label"] for m in c.got[keys.SIM_TRUTH]] == labels
            assert any(m["recording"] for m in c.got[keys.TEACH_STATE])
    finally:
        svc.stop()
        th.join(10)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_service_process_exits_cleanly_on_signal(router, sig):
    p = subprocess.Popen([*SERVICE_CMD, "sim", "--connect", router, "--namespace", "intap/sig"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        from shared.session import SessionSettings
        with open_session(SessionSettings(connect=[router], namespace="intap/sig")) as s:
            end = time.monotonic() + 20
            while "sim" not in alive_services(s, 0.3):
                assert time.monotonic() < end and p.poll() is None, p.stderr.read().decode()
            p.send_signal(sig)
            assert p.wait(10) == 0
            time.sleep(0.3)
            assert "sim" not in alive_services(s, 0.3)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_every_pedal_recording_gets_its_own_demo_id(sim, zsettings):
    with open_session(zsettings) as s:
        c = Collector(s, [keys.TEACH_STATE])
        time.sleep(0.3)
        for i in range(4):
            s.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": 1.0 + i, "pedal": "teach"}))
            time.sleep(0.3)
        ids = [m["demo_id"] for m in c.got[keys.TEACH_STATE] if m["recording"]]
        assert len(set(ids)) == 2, ids


def test_several_cells_in_one_process(router):
    """`intap sim --cells 3`: three cells, each in its own namespace with its own stream, health and teacher
    (the third demonstrates while the others stream on), served by one loop; SIGTERM stops all three."""
    from shared.session import SessionSettings
    p = subprocess.Popen([*SERVICE_CMD, "sim", "--cells", "3", "--speed", "4", "--connect", router,
                          "--namespace", "intap/multi4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    names = ["intap/multi4", "intap/multi5", "intap/multi6"]
    try:
        with open_session(SessionSettings(connect=[router], namespace="")) as s:
            end = time.monotonic() + 30
            while not all(f"{ns}/service/sim" in {str(r.ok.key_expr) for r in s.liveliness().get(
                    "intap/*/service/*", timeout=1.0) if r.ok is not None} for ns in names):
                assert time.monotonic() < end and p.poll() is None, p.stderr.read().decode()
                time.sleep(0.3)
            got: dict[str, list[float]] = {ns: [] for ns in names}
            subs = [s.declare_subscriber(f"{ns}/{keys.ROBOT_FT}", lambda x, ns=ns: got[ns].append(
                schema.decode(keys.ROBOT_FT, x.payload.to_bytes())["t"])) for ns in names]
            reply = call(s, f"{names[2]}/{keys.SIM_TEACHER}", {"scenario": "stamping", "seed": 3}, timeout=120)
            assert reply["scenario"] == "stamping" and reply["truth"]
            healths = [call(s, f"{ns}/{keys.service_health('sim')}") for ns in names]
            for sub in subs:
                sub.undeclare()
            for ns in names:  # each cell its own 500 Hz stream, in order, nothing from another cell
                t = got[ns]
                assert len(t) > 1000 and all(b > a for a, b in zip(t, t[1:], strict=False)), ns
            assert [h["demo_id"] != "" for h in healths] == [False, False, True]
            assert not healths[0]["teaching"] and healths[0]["counters"]["published.robot/ft"] > 1000
            p.send_signal(signal.SIGTERM)
            assert p.wait(10) == 0
            time.sleep(0.3)
            left = {str(r.ok.key_expr) for r in s.liveliness().get("intap/*/service/*", timeout=1.0) if r.ok}
            assert not any(ns in k for ns in names for k in left), left
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_cells_out_of_range_is_one_clear_error(router):
    out = subprocess.run([*SERVICE_CMD, "sim", "--cells", "0", "--connect", router], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0 and "--cells must be between 1 and 64, got 0" in out.stderr
    assert "Traceback" not in out.stderr
