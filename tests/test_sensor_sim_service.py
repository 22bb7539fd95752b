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

SERVICE_CMD = [sys.executable, "-c", "import sys; from shared.cli import main; sys.exit(main())"]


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
        s.put(keys.ROBOT_CMD, schema.pack({"t": 1.0, "p": [0.4, 0, float("nan")], "q": [1, 0, 0, 0]}))
        s.put(keys.ROBOT_CMD, schema.pack({"t": 1.0, "p": [0.4, 0, 0.3], "q": [1, 0, 0, 0], "gripper": "wiggle"}))
        s.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, {"t": 1.0, "p": [5.0, 0, 0.3], "q": [1, 0, 0, 0]}))
        time.sleep(0.5)
        h = call(s, keys.service_health("sim"))
        assert h["counters"].get("rejected.robot/cmd", 0) == 2
        assert h["counters"].get("rejected.robot/cmd.range", 0) == 1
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
