"""The viewer service over a real Zenoh router, its flags, and the headless web viewer it serves."""

from __future__ import annotations

import argparse
import threading
import time
import urllib.request

import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from services.viewer import core, outputs
from services.viewer.service import ViewerOptions, ViewerService
from shared import keys, schema
from shared.service import call
from shared.session import open_session
from tests.conftest import free_port, wait_for
from tests.unit.test_viewer_core import Rrd, rgba


def run(svc: ViewerService) -> threading.Thread:
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False})
    th.start()
    assert svc.wait_ready(30)
    return th


@pytest.mark.slow
def test_service_logs_published_messages(zsettings, tmp_path):
    path = tmp_path / "live.rrd"
    svc = ViewerService(zsettings, ViewerOptions(viewer="none", save=str(path)))
    th = run(svc)
    try:
        with open_session(zsettings) as s:
            time.sleep(0.3)
            s.put(keys.ROBOT_TOOL, schema.encode(keys.ROBOT_TOOL, {"name": "g", "mass": 0.5, "com": [0, 0, 0]}))
            wait_for(lambda: svc.bridge.tool is not None, 5)  # the wrench is compensated once it is known
            for i in range(200):
                t = i * 0.002
                s.put(keys.ROBOT_POSE, schema.encode(keys.ROBOT_POSE, {"t": t, "p": [0.4, 0, 0.3], "q": [1, 0, 0, 0]}))
                s.put(keys.ROBOT_FT, schema.encode(keys.ROBOT_FT, {"t": t, "f": [0, 0, -4.905], "tau": [0, 0, 0]}))
            s.put(keys.ROBOT_FT, b"\xc1 not msgpack")
            s.put(keys.ROBOT_GRIPPER, schema.encode(keys.ROBOT_GRIPPER, {"t": 0.1, "width": 1.0, "status": -1}))
            s.put(keys.GRAPH_PRELIMINARY, schema.encode(keys.GRAPH_PRELIMINARY, {"demo_id": "d", "rev": 1, "skills": [
                {"index": 0, "id": "a", "label": "move", "t_start": 0.0, "t_end": 0.4, "status": "predicting",
                 "demo_id": "d"}]}))
            s.put(keys.EXECUTOR_STATUS, schema.encode(keys.EXECUTOR_STATUS, {"t": 0.5, "state": "idle"}))
            wait_for(lambda: svc.bridge.counters.get(keys.ROBOT_FT, 0) == 200, 10)
            wait_for(lambda: keys.EXECUTOR_STATUS in svc.bridge.counters, 5)
            health = call(s, keys.service_health("viewer"))
        assert health["counters"]["rejected.robot/ft"] == 1
        assert health["logged"][keys.ROBOT_FT] == 200
        assert health["outputs"] == [f"file {path}"]
    finally:
        svc.stop()
        th.join(10)
    assert not th.is_alive()
    rrd = Rrd(path)
    t, force = rrd.column(core.FORCE, "Scalars:scalars")
    assert len(t) == 40  # 0.4 s of 500 Hz wrench at the 100 Hz the plots show
    assert max(abs(f[2]) for f in force) < 1e-4  # the tool's weight, compensated
    assert rrd.states(core.LANES["live"].path) == [(0.4, "move")]  # the guess, when it was made
    _, colours = rrd.column(core.GRAPH_NODES, "GraphNodes:colors")
    assert colours[-1] == [rgba((250, 215, 50))]  # predicting: yellow
    assert rrd.column(core.GRIPPER_WIDTH, "Scalars:scalars")[1] == [[1.0]]
    # the file was rewritten for a browser: one layout, the final one, and few chunks
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    chunks = [c.entity_path for c in reader.stream().to_chunks()]
    assert max(chunks.count(e) for e in set(chunks)) <= 2, sorted(chunks)


def test_flags_build_the_options():
    parser = argparse.ArgumentParser()
    ViewerService.add_arguments(parser)
    args = parser.parse_args(["--viewer", "web", "--save", "x.rrd", "--web-port", "8001", "--grpc-port", "8002",
                              "--bind", "0.0.0.0", "--no-compensation"])
    args.zenoh_namespace = "intap/x"
    svc = ViewerService.from_args(args)
    assert svc.options == ViewerOptions(viewer="web", save="x.rrd", bind="0.0.0.0", web_port=8001, grpc_port=8002,
                                        compensate=False)
    assert svc.settings.namespace == "intap/x"


def test_nowhere_to_log_and_bad_files_are_refused(tmp_path):
    rec = rr.RecordingStream("intap_test", recording_id="refused")
    with pytest.raises(ValueError, match="nothing to log to"):
        outputs.connect(rec, rrb.Blueprint(), viewer="none")
    with pytest.raises(ValueError, match="wants an .rrd file"):
        outputs.connect(rec, rrb.Blueprint(), viewer="none", save=tmp_path / "x.txt")
    with pytest.raises(ValueError, match="does not exist"):
        outputs.connect(rec, rrb.Blueprint(), viewer="none", save=tmp_path / "no" / "x.rrd")
    with pytest.raises(ValueError, match="viewer must be one of"):
        outputs.connect(rec, rrb.Blueprint(), viewer="vr")


def page(url: str) -> str:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.read().decode("utf-8", "replace")


def test_headless_service_serves_the_web_viewer_and_stops_it(zsettings, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    said: list[str] = []
    web_port, grpc_port = free_port(), free_port()
    svc = ViewerService(zsettings, ViewerOptions(web_port=web_port, grpc_port=grpc_port), announce=said.append)
    th = run(svc)
    try:
        web = svc.outputs.web
        assert web is not None and web.proc.poll() is None
        assert said == [f"viewer logging to web viewer {web.url}"]
        assert web.url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}")
        assert "Rerun" in page(f"http://127.0.0.1:{web_port}/")
        proc = web.proc
    finally:
        svc.stop()
        th.join(15)
    assert not th.is_alive()
    assert proc.poll() is not None
    assert not outputs._port_open("127.0.0.1", web_port)


def test_web_viewer_refuses_a_busy_port():
    web = outputs.WebViewer(web_port=free_port(), grpc_port=free_port())
    with web:
        other = outputs.WebViewer(web_port=web.web_port, grpc_port=free_port())
        with pytest.raises(outputs.ViewerStartError, match=f"port {web.web_port} is in use"):
            other.start()
    assert web.proc is None


@pytest.mark.slow
def test_a_finished_session_rrd_loads_whole_in_headless_chromium(tmp_path):
    """A session's .rrd as the service leaves it (compacted, its final layout its only one) loads whole in the
    Rerun web viewer in a real headless Chromium: the viewer reports no source loading and holds the robot
    time line to the file's end (the load time itself is `intap bench --only viewer_rrd_load`)."""
    from pathlib import Path

    from services.viewer import bench

    if not Path(bench.CHROMIUM).exists():
        pytest.skip(f"no browser: {bench.CHROMIUM} is not installed (apt-get install chromium)")
    pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed")
    path = tmp_path / "session.rrd"
    bench.session_rrd(path, seconds=20.0)
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert bench.rrd_end(path) == pytest.approx(19.998e9, abs=1e7)
    app_s, load_s = bench.load_time(path, timeout=600.0)  # a loaded 2-core machine: minutes, not seconds
    assert app_s > 0 and load_s > 0


def test_a_file_that_cannot_be_finished_is_left_as_it_was(tmp_path):
    path = tmp_path / "broken.rrd"
    path.write_bytes(b"not an rrd file at all")
    with pytest.raises(OSError, match="broken.rrd"):
        outputs.finish_rrd(path, rrb.Blueprint())
    assert path.read_bytes() == b"not an rrd file at all"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.rrd"]  # no parts left behind
