"""`intap bench` for the viewer: the bridge's cost per robot sample at the live rates (500 Hz wrench and pose,
100 Hz gripper, flushed every 50 ms), logging to an .rrd file, with Rerun's own encoding threads counted."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

from services.viewer import core
from shared import keys
from shared.bench import Result

#: CPU per message (this process, all threads): 1100 messages/s at 50 us is 5.5 % of one core
TARGET_US = 50.0


def bridge_cost(seconds: float = 60.0) -> tuple[float, float, int]:
    """(wall us per message in the bridge, CPU us per message of the whole process, messages) for
    `seconds` of robot data: ft and pose at 500 Hz, gripper at 100 Hz, a flush every 50 ms."""
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        rec = rr.RecordingStream("intap_bench", recording_id="bench")
        rec.save(Path(tmp) / "bench.rrd")
        bridge = core.ViewerBridge(rec, compensate=core.tool_weight_compensation)
        bridge.handle(keys.ROBOT_TOOL, {"name": "gripper", "mass": 0.85, "com": [0.0, 0.0, 0.05], "t": 0.0})
        messages: list[tuple[str, dict]] = []
        for i in range(int(seconds * 500)):
            t = i / 500
            f = rng.normal(size=6).tolist()
            messages.append((keys.ROBOT_FT, {"t": t, "f": f[:3], "tau": f[3:]}))
            messages.append((keys.ROBOT_POSE, {"t": t, "p": [0.4 + 0.1 * np.sin(t), 0.0, 0.3], "q": [1.0, 0, 0, 0]}))
            if i % 5 == 0:
                messages.append((keys.ROBOT_GRIPPER, {"t": t, "width": 1.0, "status": -1}))
        per_flush = len(messages) // int(seconds / 0.05)
        cpu0, wall = time.process_time(), 0.0
        for start in range(0, len(messages), per_flush):
            t0 = time.perf_counter()
            for key, msg in messages[start:start + per_flush]:
                bridge.handle(key, msg)
            bridge.flush()
            wall += time.perf_counter() - t0
        rec.flush()
        cpu = time.process_time() - cpu0
        rec.disconnect()
    n = len(messages)
    return 1e6 * wall / n, 1e6 * cpu / n, n


def _bench() -> Result:
    wall_us, cpu_us, n = bridge_cost()
    return Result("viewer: cost per robot message", cpu_us, "us", f"<= {TARGET_US:g} us", cpu_us <= TARGET_US,
                  f"process CPU incl. Rerun's threads; {wall_us:.1f} us in the bridge itself; {n} messages")


BENCHES = {"viewer_message_cost": _bench}


# ---- how long a browser takes to load a session's .rrd (`intap bench --only viewer_rrd_load`) ------------
#: a person opening a demonstration's recording waits at most this long (headless Chromium, software GL)
LOAD_TARGET_S = 10.0
CHROMIUM = "/usr/bin/chromium"


def session_rrd(path: Path, seconds: float = 120.0) -> None:
    """The .rrd of a live session of `seconds` robot time as the service writes it: 500 Hz wrench and pose,
    100 Hz gripper, 10 skills taught, a question, 9 skills executed; finished as at the service's stop."""
    from services.viewer.blueprint import blueprint
    from services.viewer.outputs import finish_rrd

    rng = np.random.default_rng(0)
    rec = rr.RecordingStream("intap", recording_id="load-bench")
    rec.set_sinks(rr.FileSink(path))
    rec.send_blueprint(blueprint())
    bridge = core.ViewerBridge(rec, compensate=core.tool_weight_compensation)
    bridge.handle(keys.ROBOT_TOOL, {"name": "gripper", "mass": 0.85, "com": [0.0, 0.0, 0.05], "t": 0.0})
    labels = ["move", "pick", "move", "press", "move", "press", "move", "press", "place", "move"]
    cut = np.linspace(0.25 * seconds, 0.5 * seconds, len(labels) + 1)
    skills = [{"index": i, "id": f"s{i}", "label": a, "t_start": float(cut[i]), "t_end": float(cut[i + 1]),
               "status": "final", "demo_id": "d"} for i, a in enumerate(labels)]
    for i in range(int(seconds * 500)):
        t = i / 500
        f = rng.normal(size=6).tolist()
        bridge.handle(keys.ROBOT_FT, {"t": t, "f": f[:3], "tau": f[3:]})
        bridge.handle(keys.ROBOT_POSE, {"t": t, "p": [0.4 + 0.1 * np.sin(t), 0.0, 0.3], "q": [1.0, 0, 0, 0]})
        if i % 5 == 0:
            bridge.handle(keys.ROBOT_GRIPPER, {"t": t, "width": 1.0 if t < 0.4 * seconds else 0.3, "status": -1})
        if i % 25 == 0:
            bridge.flush()
            now = [s for s in skills if s["t_start"] <= t]
            if now and t < cut[-1]:
                bridge.handle(keys.GRAPH_PRELIMINARY, {"demo_id": "d", "rev": i, "t_data": t, "skills": [
                    {**s, "t_end": min(s["t_end"], t), "status": "predicting"} for s in now]})
        if i == int(cut[-1] * 500):
            bridge.handle(keys.GRAPH_FINAL, {"demo_id": "d", "skills": skills})
            bridge.handle(keys.GRAPH_CURRENT, {"rev": 1, "skills": skills})
        k = (t - 0.6 * seconds) / (0.35 * seconds) * 9
        if 0 <= k < 9 and i % 500 == 0:
            bridge.handle(keys.EXECUTOR_STATUS, {"t": t, "state": "running", "skill_index": int(k),
                                                 "label": labels[int(k)]})
    bridge.flush(final=True)
    rec.flush()
    rec.disconnect()
    finish_rrd(path, blueprint(bridge.lanes_with_data))


def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return value, i


def _fields(b: bytes) -> list[tuple[int, int | bytes]]:
    """The top-level fields of a protobuf message (field number, varint or bytes); no schema needed."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        wire = key & 7
        if wire == 0:
            value, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            value, i = b[i:i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = b[i:i + n], i + n
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {i}")
        out.append((key >> 3, value))
    return out


def viewer_loaded(state: bytes, timeline: str = core.TIMELINE) -> tuple[bool, int]:
    """From the web viewer's `viewer_state()` (a GetStateResponse of its Viewer Control API): whether it is
    still loading a source (field 7) and the end of `timeline` it holds (recordings: field 3; timelines:
    field 2 {1: {1: name}, 3: {1: start, 2: end}}), in ns."""
    top = _fields(state)
    end = 0
    for number, recording in top:
        if number != 3 or not isinstance(recording, bytes):
            continue
        for field_number, tl in _fields(recording):
            if field_number != 2 or not isinstance(tl, bytes):
                continue
            parts = dict(_fields(tl))
            name = dict(_fields(parts.get(1, b""))).get(1, b"")
            if name == timeline.encode() and isinstance(parts.get(3), bytes):
                end = max(end, int(dict(_fields(parts[3])).get(2, 0)))
    return any(number == 7 for number, _ in top), end


def rrd_end(path: Path, timeline: str = core.TIMELINE) -> int:
    """The last time on `timeline` in the recording at `path` (ns)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    end = 0
    for chunk in RrdReader(path).stream().to_chunks():
        if timeline in chunk.timeline_names and chunk.num_rows:
            end = max(end, pc.max(chunk.to_record_batch().column(timeline).cast(pa.int64())).as_py())
    return end


def load_time(path: Path, timeout: float = 300.0, screenshot: Path | None = None) -> tuple[float, float]:
    """(seconds from opening the page until the viewer app runs, seconds from then until it has loaded the
    .rrd at `path`: no source loading and the robot time line reaching the file's end), in headless Chromium
    against `rerun --serve-web`, the file served over HTTP; optionally a 1920x1080 screenshot after it."""
    import functools
    import http.server
    import socket
    import threading

    from playwright.sync_api import sync_playwright

    from services.viewer.outputs import WebViewer

    end = rrd_end(path)

    class Handler(http.server.SimpleHTTPRequestHandler):
        def end_headers(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")  # the viewer's page is on another port
            super().end_headers()

        def log_message(self, *args: object) -> None:
            pass

    files = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                            functools.partial(Handler, directory=str(path.parent)))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    ports = []  # free ones for the viewer's page and its gRPC proxy
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    web = WebViewer(web_port=ports[0], grpc_port=ports[1])
    try:
        web.start()
        url = (f"http://127.0.0.1:{web.web_port}/?url=http%3A%2F%2F127.0.0.1%3A{files.server_port}%2F{path.name}")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                "--disable-background-networking", "--no-first-run"])
            try:
                page = browser.new_page(viewport={"width": 1920, "height": 1080})
                t0 = time.monotonic()
                page.goto(url)
                page.wait_for_function("window._handle !== undefined", timeout=timeout * 1000)
                started = time.monotonic()
                while True:
                    state = page.evaluate("Array.from(window._handle.viewer_state())")
                    loading, shown_end = viewer_loaded(bytes(state))
                    if not loading and shown_end >= end:
                        break
                    if time.monotonic() - started > timeout:
                        raise TimeoutError(f"the web viewer had loaded {shown_end / 1e9:.1f} s of "
                                           f"{end / 1e9:.1f} s of robot time after {timeout:g} s")
                    time.sleep(0.1)
                loaded = time.monotonic()
                if screenshot is not None:
                    time.sleep(2.0)  # a few frames for the views to lay out
                    page.screenshot(path=str(screenshot))
            finally:
                browser.close()
    finally:
        web.stop()
        files.shutdown()
    return started - t0, loaded - started


def _load_bench() -> Result:
    if not Path(CHROMIUM).exists():
        return Result("viewer: a session's .rrd loaded in the browser", float("nan"), "s",
                      f"<= {LOAD_TARGET_S:g} s", False, f"not measured: {CHROMIUM} is not installed")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "session.rrd"
        session_rrd(path)
        from rerun.chunk import RrdReader

        chunks = sum(1 for _ in RrdReader(path).stream().to_chunks())
        app_s, load_s = load_time(path)
        size = path.stat().st_size
    return Result("viewer: a session's .rrd loaded in the browser", load_s, "s", f"<= {LOAD_TARGET_S:g} s",
                  load_s <= LOAD_TARGET_S,
                  f"120 s of robot time, {size / 1e6:.2f} MB, {chunks} recording chunks; headless Chromium "
                  f"(software GL) at 1920x1080, after the viewer app started ({app_s:.1f} s); "
                  f"load average {os.getloadavg()[0]:.1f}")


OPTIONAL_BENCHES = {"viewer_rrd_load": _load_bench}
