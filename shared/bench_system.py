"""System benchmarks for `intap bench`: the live path over Zenoh, measured with real processes.

- `live_latency_p99`: a sensor sample published at 500 Hz -> the `graph/preliminary` that reflects it
  (its `t_data` is that sample's time or later), p99, with the segmenter service as its own process;
- `segmenter_memory`: that process's peak resident memory (VmHWM) after segmenting the demonstration.
"""

from __future__ import annotations

import subprocess
import time
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from shared import keys, schema
from shared.bench import Result
from shared.cli_main import SERVICE_CMD
from shared.service import alive_services
from shared.session import SessionSettings, open_session, router_settings

NAMESPACE = "intap/bench"


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


@cache
def _live_run() -> dict[str, Any]:
    """Publish a simulated stamping demonstration at real time to a segmenter process; measure."""
    from services.sensor_sim.simulate import simulate

    rec = simulate("stamping", 11)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    settings = SessionSettings(mode="client", connect=[endpoint], namespace=NAMESPACE)
    with open_session(router_settings([endpoint])):
        proc = subprocess.Popen([*SERVICE_CMD, "segmenter", "--connect", endpoint, "--namespace", NAMESPACE],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with open_session(settings) as s:
                end = time.monotonic() + 60
                while "segmenter" not in alive_services(s, 0.3):
                    if time.monotonic() > end or proc.poll() is not None:
                        raise RuntimeError("the segmenter service did not start")
                published: dict[float, float] = {}
                latencies: list[float] = []

                def on_preliminary(sample: Any) -> None:
                    now = time.perf_counter()
                    msg = schema.decode(keys.GRAPH_PRELIMINARY, sample.payload.to_bytes())
                    sent = published.get(msg.get("t_data", -1.0))
                    if sent is not None:
                        latencies.append(now - sent)

                sub = s.declare_subscriber(keys.GRAPH_PRELIMINARY, on_preliminary)
                pubs = {k: s.declare_publisher(k) for k in keys.RECORDED_KEYS}
                messages = list(rec.messages())
                t_first = messages[0][1]
                start = time.perf_counter() + 0.5
                for key, t, msg in messages:
                    delay = start + (t - t_first) - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    if key in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER):
                        published.setdefault(t, time.perf_counter())
                    pubs[key].put(schema.encode(key, msg))
                time.sleep(2.0)
                sub.undeclare()
                rss = _peak_rss_mb(proc.pid)
        finally:
            proc.terminate()
            proc.wait(15)
    return {"latencies_ms": np.array(latencies) * 1000.0, "rss_mb": rss, "duration_s": rec.duration}


def bench_latency() -> Result:
    run = _live_run()
    lat = run["latencies_ms"]
    if not len(lat):
        return Result("live_latency_p99", float("nan"), "ms", "<= 25 ms", False, "no graph/preliminary received")
    p99 = float(np.percentile(lat, 99))
    return Result("live_latency_p99", p99, "ms", "<= 25 ms", p99 <= 25.0,
                  f"{len(lat)} updates over {run['duration_s']:.0f} s at 500 Hz; median {np.median(lat):.1f} ms, "
                  f"max {lat.max():.1f} ms")


def bench_memory() -> Result:
    rss = _live_run()["rss_mb"]
    return Result("segmenter_memory", rss, "MB", "<= 300 MB", rss <= 300.0, "peak RSS of the segmenter process")


BENCHES = {"live_latency_p99": bench_latency, "segmenter_memory": bench_memory}

