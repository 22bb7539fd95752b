"""System benchmarks for `intap bench`: the live path over Zenoh, measured with real processes.

- `live_latency_p99`: a sensor sample published at 500 Hz -> the `graph/preliminary` that reflects it
  (its `t_data` is that sample's time or later), p99, with the segmenter service as its own process;
- `segmenter_memory`: that process's peak resident memory (VmHWM) after segmenting the demonstration.
- `load` (optional, `intap bench --only load`; cells from `INTAP_BENCH_CELLS`, default 10): that many cells
  (namespaces `intap/cell0..N-1`) through one router, each streaming at 500 Hz from the simulator (all cells
  in one `intap sim --cells N` process; `INTAP_BENCH_SIM_PROCESSES=1`: a sim process per cell) with a
  segmenter process of its own, every simulated person teaching at once. Per cell: `robot/ft` samples lost
  (gaps in the 2 ms grid of sample times as a subscriber on the router sees them) or misrouted (a time that
  does not follow the cell's own sequence), and the latency from a sample's publication (its Zenoh
  timestamp, which the sim's session gives it on this same machine's clock: ARCHITECTURE.md section 8's
  "sensor sample published") to the arrival there of the `graph/preliminary` that reflects it (its `t_data`),
  p99; a cell is held when nothing was lost or misrouted (nor dropped by its segmenter's queue) and its p99
  is within the 25 ms target. Also the CPU of every process (utime + stime, % of one core) while the cells
  taught.
- `mesh` (optional, `intap bench --only mesh`; `INTAP_BENCH_CELLS` likewise): the same cells over three routers
  linked in a line A - B - C (docs/topology.md; Python sessions in router mode, B linked to A and C): the first
  half of the cells (sim process + segmenters) on A, the rest on B, the teaching asked from C; the latency ends
  at the `graph/preliminary`'s arrival at C, the operator's router (two hops from A's cells, one from B's), with
  the same figure at the cell's own router beside it; `robot/ft` lost/misrouted as the cell's own router sees
  them. Held as for `load`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import tempfile
import threading
import time
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from cli.system import SERVICE_CMD
from shared import keys, schema
from shared.bench import Result
from shared.service import RemoteError, alive_services, call
from shared.session import SessionSettings, open_session, router_settings

NAMESPACE = "intap/bench"
LATENCY_TARGET_MS = 25.0
log = logging.getLogger(__name__)


def _load() -> str:
    return "load average " + "/".join(f"{x:.1f}" for x in os.getloadavg())


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (/proc/<pid>/stat), 0 if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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


def _load_run(cells: int, scenario: str = "stamping-incorrect", timeout_s: float = 300.0,
              mesh: bool = False) -> dict[str, Any]:
    """Run `cells` cells (sim + segmenter processes each) while every one is taught: through one router, or
    (`mesh`) through three routers in a line A - B - C (docs/topology.md), the first half of the cells on A,
    the rest on B, the teaching and the latency's end on C (the operator's router)."""
    names = [f"intap/cell{i}" for i in range(cells)]
    ends = {r: f"tcp/127.0.0.1:{_free_port()}" for r in (("A", "B", "C") if mesh else ("A",))}
    half = (cells + 1) // 2 if mesh else cells
    home = {ns: "A" if i < half else "B" for i, ns in enumerate(names)}  # the router each cell's services use
    groups = [(r, [ns for ns in names if home[ns] == r]) for r in ("A", "B")]
    groups = [(r, g) for r, g in groups if g]
    procs: list[subprocess.Popen[bytes]] = []
    # the observer's subscribers sit on the routers' own sessions (no hop of their own) and only store what
    # came, decoding later: a slow subscriber would make the router drop samples to it (the sims publish
    # with congestion control DROP) and count as lost. robot/ft: (publication timestamp, key, payload), on the
    # cell's own router; graph/preliminary: (arrival in seconds since the epoch, key, payload), on the
    # operator's router (C; the one router without a mesh) and, in a mesh, on the cell's own router too
    sent: list[tuple[Any, str, bytes]] = []
    samples: list[tuple[float, str, bytes]] = []
    local: list[tuple[float, str, bytes]] = []
    with contextlib.ExitStack() as stack, tempfile.TemporaryFile() as logs:
        # A and C listen; B (the middle) links to both
        hubs = {r: stack.enter_context(open_session(router_settings([ends[r]]))) for r in ends if r != "B"}
        if mesh:
            hubs["B"] = stack.enter_context(open_session(router_settings([ends["B"]],
                                                                         connect=[ends["A"], ends["C"]])))
        operator = "C" if mesh else "A"
        try:
            # the cells' simulators in one process per router (`intap sim --cells N`: one wake-up a tick for all
            # of them), or (INTAP_BENCH_SIM_PROCESSES=1) one process per cell
            apart = os.environ.get("INTAP_BENCH_SIM_PROCESSES") == "1"
            sims = [["sim", "--seed", str(names.index(ns)), "--namespace", ns, "--connect", ends[r]]
                    for r, g in groups for ns in g] if apart else [
                ["sim", "--cells", str(len(g)), "--seed", str(names.index(g[0])), "--namespace", g[0],
                 "--connect", ends[r]] for r, g in groups]
            segmenters = [["segmenter", "--namespace", ns, "--connect", ends[home[ns]]] for ns in names]
            for service in [*sims, *segmenters]:
                procs.append(subprocess.Popen([*SERVICE_CMD, *service], stdout=subprocess.DEVNULL, stderr=logs))
            settings = SessionSettings(mode="client", connect=[ends[operator]], namespace="")
            with open_session(settings) as s:
                want = {f"{ns}/service/{svc}" for ns in names for svc in ("sim", "segmenter")}
                end = time.monotonic() + 180
                while True:
                    up = {str(r.ok.key_expr) for r in s.liveliness().get("intap/*/service/*", timeout=1.0)
                          if r.ok is not None}
                    if want <= up:
                        break
                    if time.monotonic() > end or any(p.poll() is not None for p in procs):
                        logs.seek(0)
                        tail = logs.read().decode(errors="replace").strip().splitlines()[-3:]
                        raise RuntimeError(f"load: {len(want - up)} of {len(want)} services did not start "
                                           f"({', '.join(sorted(want - up)[:4])}...); last log lines: {tail}")
                    time.sleep(0.5)
                put, put_ft, put_local = samples.append, sent.append, local.append
                subs = [hubs[operator].declare_subscriber(f"intap/*/{keys.GRAPH_PRELIMINARY}", lambda x: put(
                    (time.time(), str(x.key_expr), x.payload.to_bytes())))]
                # in a mesh each cell's own, on its router (a wildcard would draw the other router's cells across)
                for hub, ns in [(hubs["A"], "intap/*")] if not mesh else [(hubs[home[ns]], ns) for ns in names]:
                    subs.append(hub.declare_subscriber(f"{ns}/{keys.ROBOT_FT}", lambda x: put_ft(
                        (x.timestamp, str(x.key_expr), x.payload.to_bytes()))))
                    if mesh:
                        subs.append(hub.declare_subscriber(f"{ns}/{keys.GRAPH_PRELIMINARY}", lambda x: put_local(
                            (time.time(), str(x.key_expr), x.payload.to_bytes()))))
                before = {ns: _counters(s, ns) for ns in names}
                cpu0 = [_cpu_s(p.pid) for p in procs] + [_cpu_s(os.getpid())]
                replies: dict[str, str] = {}

                def teach(ns: str, seed: int) -> None:
                    try:
                        reply = call(s, f"{ns}/{keys.SIM_TEACHER}", {"scenario": scenario, "seed": seed},
                                     timeout=timeout_s)
                        replies[ns] = str(reply["demo_id"])
                    except RemoteError as e:
                        replies[ns] = f"error: {e}"

                t0 = time.perf_counter()
                threads = [threading.Thread(target=teach, args=(ns, 100 + i)) for i, ns in enumerate(names)]
                for th in threads:
                    th.start()
                for th in threads:
                    th.join(timeout_s + 10)
                time.sleep(2.0)
                wall = time.perf_counter() - t0
                cpu1 = [_cpu_s(p.pid) for p in procs] + [_cpu_s(os.getpid())]
                cpu = [(b - a) / wall * 100.0 for a, b in zip(cpu0, cpu1, strict=True)]
                after = {ns: _counters(s, ns) for ns in names}
                for sub in subs:
                    sub.undeclare()
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    # (a sample without a timestamp has no latency: its cell is not held)
    ft = [(ts.get_time().timestamp() if ts is not None else float("nan"), key, data) for ts, key, data in sent]
    rows = _per_cell(names, samples + ft, before, after, replies)
    if mesh:  # the same updates as the cell's own router saw them: what the mesh adds is the difference
        for row, near in zip(rows, _per_cell(names, local + ft, before, after, replies), strict=True):
            row |= {"router": home[row["namespace"]], "p99_own_router_ms": near["p99_ms"],
                    "median_own_router_ms": near["median_ms"], "updates_own_router": near["updates"]}
    # per process, % of one core while the cells taught: the sim process(es), the segmenters, then this one
    return {"cells": rows, "wall_s": wall,
            "cpu": {"sim": cpu[:len(sims)], "segmenter": cpu[len(sims):-1], "router_bench": cpu[-1]}}


def _counters(s: Any, ns: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for svc in ("sim", "segmenter"):
        try:
            h = call(s, f"{ns}/{keys.service_health(svc)}", timeout=5.0)
        except RemoteError as e:
            log.warning("load: no health from %s/%s: %s", ns, svc, e)
            continue
        out[svc] = h["counters"]
    return out


def _delta(before: dict[str, Any], after: dict[str, Any], svc: str, name: str) -> int:
    return int(after.get(svc, {}).get(name, 0)) - int(before.get(svc, {}).get(name, 0))


def _per_cell(names: list[str], samples: list[tuple[float, str, bytes]], before: dict[str, Any],
              after: dict[str, Any], replies: dict[str, str]) -> list[dict[str, Any]]:
    ft: dict[str, list[tuple[float, float]]] = {ns: [] for ns in names}  # ns -> [(t, publication)]
    prelim: dict[str, list[tuple[float, float]]] = {ns: [] for ns in names}  # ns -> [(t_data, arrival)]
    for arrival, key, data in samples:
        ns, _, rel = key.partition("/")
        ns2, _, rel = rel.partition("/")
        ns = f"{ns}/{ns2}"
        if ns not in ft:
            continue
        try:
            msg = schema.decode(rel, data)
        except schema.SchemaError:
            continue
        if rel == keys.ROBOT_FT:
            ft[ns].append((msg["t"], arrival))
        elif "t_data" in msg:
            prelim[ns].append((msg["t_data"], arrival))
    out = []
    for ns in names:
        ts = np.array([t for t, _ in ft[ns]])
        steps = np.round(np.diff(ts) / 0.002) if len(ts) > 1 else np.zeros(0)
        lost = int(np.sum(steps[steps > 1] - 1))
        misrouted = int(np.sum(steps <= 0))  # a time that does not follow on: another cell's, or a repeat
        seen = {round(t, 6): a for t, a in ft[ns]}
        lat = np.array([(a - seen[round(t, 6)]) * 1000.0 for t, a in prelim[ns] if round(t, 6) in seen])
        p99 = float(np.percentile(lat, 99)) if len(lat) else float("nan")
        out.append({
            "namespace": ns, "demo": replies.get(ns, "no reply"), "ft_received": len(ts), "lost": lost,
            "misrouted": misrouted, "updates": len(lat), "p99_ms": p99,
            "median_ms": float(np.median(lat)) if len(lat) else float("nan"),
            "sim_published_ft": _delta(before[ns], after[ns], "sim", f"published.{keys.ROBOT_FT}"),
            "segmenter_received_ft": _delta(before[ns], after[ns], "segmenter", f"received.{keys.ROBOT_FT}"),
            "segmenter_dropped": _delta(before[ns], after[ns], "segmenter", "dropped.queue_full"),
            "sim_clock_jumps": _delta(before[ns], after[ns], "sim", "clock_jumps"),
        })
        r = out[-1]
        r["held"] = (bool(len(lat)) and lost == 0 and misrouted == 0 and r["segmenter_dropped"] == 0
                     and p99 <= LATENCY_TARGET_MS and not r["demo"].startswith(("error", "no reply")))
    return out


def bench_load() -> Result:
    cells = int(os.environ.get("INTAP_BENCH_CELLS", "10"))
    if cells < 1:
        raise ValueError(f"INTAP_BENCH_CELLS must be at least 1, got {cells}")
    run = _load_run(cells)
    rows, cpu = run["cells"], run["cpu"]
    held = sum(r["held"] for r in rows)
    for r in rows:
        log.info("load %s", r)
    p99 = [r["p99_ms"] for r in rows]
    detail = (f"{held}/{cells} cells held (0 lost/misrouted/dropped, p99 <= {LATENCY_TARGET_MS:g} ms); lost "
              f"{sum(r['lost'] for r in rows)}, misrouted {sum(r['misrouted'] for r in rows)} of "
              f"{sum(r['ft_received'] for r in rows)} robot/ft; p99 per cell "
              + " ".join(f"{v:.0f}" for v in p99) + " ms; segmenter queue drops "
              f"{sum(r['segmenter_dropped'] for r in rows)}; sim clock jumps {sum(r['sim_clock_jumps'] for r in rows)};"
              f" demos failed {sum(r['demo'].startswith(('error', 'no reply')) for r in rows)}; CPU while teaching "
              f"{sum(cpu['sim']) + sum(cpu['segmenter']) + cpu['router_bench']:.0f} % of one core ("
              + (f"sim {np.mean(cpu['sim']):.1f} % each" if len(cpu['sim']) > 1 else
                 f"the {cells} sims in one process {cpu['sim'][0]:.1f} %")
              + f", segmenter {np.mean(cpu['segmenter']):.1f} % each, router + this "
              f"process {cpu['router_bench']:.1f} %; {os.cpu_count()} cores)")
    return Result(f"load_{cells}_cells", float(held), "cells", f"= {cells} held", held == cells, detail)


def bench_mesh() -> Result:
    """`bench_load` over a mesh of three routers (docs/topology.md): the cells' services on A and B, the latency
    to the `graph/preliminary`'s arrival at C, the operator's router."""
    cells = int(os.environ.get("INTAP_BENCH_CELLS", "10"))
    if cells < 2:
        raise ValueError(f"INTAP_BENCH_CELLS must be at least 2 for the mesh (cells on two routers), got {cells}")
    run = _load_run(cells, mesh=True)
    rows, cpu = run["cells"], run["cpu"]
    held = sum(r["held"] for r in rows)
    for r in rows:
        log.info("mesh %s", r)
    on = {r: [row for row in rows if row["router"] == r] for r in ("A", "B")}
    def total(name: str) -> int:
        return sum(r[name] for r in rows)

    def span(group: list[dict[str, Any]]) -> str:
        return f"{group[0]['namespace']}..{group[-1]['namespace'].rsplit('/', 1)[-1]}"

    failed = sum(r["demo"].startswith(("error", "no reply")) for r in rows)
    detail = (f"{held}/{cells} cells held (0 lost/misrouted/dropped, p99 <= {LATENCY_TARGET_MS:g} ms at router C); "
              f"routers A - B - C, cells {span(on['A'])} on A (two hops to C), {span(on['B'])} on B (one hop); "
              "p99 per cell at C " + " ".join(f"{r['p99_ms']:.0f}" for r in rows) + " ms (median "
              + " ".join(f"{r['median_ms']:.1f}" for r in rows) + "), at the cell's own router "
              + " ".join(f"{r['p99_own_router_ms']:.0f}" for r in rows) + " ms; "
              f"lost {total('lost')}, misrouted {total('misrouted')} of {total('ft_received')} robot/ft; "
              f"updates seen at C / at their own router {total('updates')} / {total('updates_own_router')}; "
              f"segmenter queue drops {total('segmenter_dropped')}; sim clock jumps {total('sim_clock_jumps')}; "
              f"demos failed {failed}; CPU while teaching "
              f"{sum(cpu['sim']) + sum(cpu['segmenter']) + cpu['router_bench']:.0f} % of one core (sims "
              + " + ".join(f"{c:.1f}" for c in cpu["sim"]) + f" %, segmenter {np.mean(cpu['segmenter']):.1f} % "
              f"each, the three routers + this process {cpu['router_bench']:.1f} %; load average "
              f"{os.getloadavg()[0]:.1f} at the end; {os.cpu_count()} cores)")
    return Result(f"mesh_{cells}_cells", float(held), "cells", f"= {cells} held", held == cells, detail)


def _first_read(folder: Path, every: int, suffix: str) -> float:
    """The time of reading 1 s of `_synthetic_recording` as a `suffix` file: in a fresh process, the imports the
    reader does on first use (pyarrow) and its first calls, start-up that the timed read leaves out
    (ARCHITECTURE.md section 8: start-up removed)."""
    from shared.recording_files import read_recording, write_recording

    path = folder / f"first.{suffix}"
    write_recording(_synthetic_recording(500, every), path)
    start = time.perf_counter()
    read_recording(path)
    return time.perf_counter() - start


CSV_READ_TARGET_X = 1000.0  # issue 23: a vectorised CSV parser reaches more than 1 000x real time


def _synthetic_recording(n: int, every: int) -> Any:
    """`n` samples of 500 Hz wrench (random), the pose at every `every`-th and the gripper at every
    2*`every`-th sample (every=1: all at every sample, as a CSV row holds them)."""
    from shared.recording import Recording

    rng = np.random.default_rng(0)
    t = np.round(np.arange(n) * 0.002, 6)
    pose_t, grip_t = t[::every], t[::2 * every if every > 1 else 1]
    pose = np.column_stack([rng.uniform(-1, 1, (len(pose_t), 3)), np.tile([1.0, 0.0, 0.0, 0.0], (len(pose_t), 1))])
    grip = np.column_stack([rng.uniform(0, 1, len(grip_t)), rng.choice([-1.0, 0.0, 1.0], len(grip_t))])
    return Recording(ft_t=t, ft=rng.normal(0, 3, (n, 6)), pose_t=pose_t, pose=pose, grip_t=grip_t, grip=grip)


def bench_csv_read(minutes: float = 20.0) -> Result:
    """`read_recording` of a CSV recording of `minutes` of 500 Hz data with a gripper (16 columns): times real
    time; the row-wise checked reader's speed is the detail (it reads files the column-wise one refuses)."""
    from shared.recording_files import CSV_COLUMNS, _csv_checked_rows, _csv_rows, read_recording, write_csv

    n = int(minutes * 60 * 500)
    rec = _synthetic_recording(n, every=1)  # a CSV row holds every column at every time
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "day.csv"
        write_csv(rec, path)
        cold = _first_read(Path(tmp), 1, "csv")
        start, cpu0 = time.perf_counter(), time.process_time()
        read_recording(path)
        took, cpu = time.perf_counter() - start, time.process_time() - cpu0
        start = time.perf_counter()
        header, rows = _csv_rows(path, CSV_COLUMNS)
        _csv_checked_rows(path, header, rows, [*CSV_COLUMNS, "gripper_width", "gripper_status"], True)
        row_wise = time.perf_counter() - start
        size = path.stat().st_size
    x = n * 0.002 / took
    return Result("csv_read", x, "x real", f">= {CSV_READ_TARGET_X:g}x", x >= CSV_READ_TARGET_X,
                  f"{minutes:g} min at 500 Hz ({size / 1e6:.0f} MB) in {took:.2f} s ({cpu:.2f} s CPU); row by row "
                  f"{n * 0.002 / row_wise:.0f}x ({row_wise:.1f} s); first read of a process (imports) {cold:.2f} s; "
                  f"{_load()}")


def bench_mcap_read(minutes: float = 10.0) -> Result:
    """`read_recording` of an MCAP recording as this project writes it (`write_mcap`): `minutes` of 500 Hz
    ft, 100 Hz pose, 50 Hz gripper; times real time; the message-by-message read's speed is the detail."""
    from shared.recording_files import _decoded, _raw_messages, _recording_of, read_recording, write_mcap

    n = int(minutes * 60 * 500)
    rec = _synthetic_recording(n, every=5)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "day.mcap"
        write_mcap(rec, path)
        cold = _first_read(Path(tmp), 5, "mcap")
        start, cpu0 = time.perf_counter(), time.process_time()
        read_recording(path)
        took, cpu = time.perf_counter() - start, time.process_time() - cpu0
        start = time.perf_counter()
        _recording_of(_decoded(path, *_raw_messages(path)))
        one_by_one = time.perf_counter() - start
        size = path.stat().st_size
    x = n * 0.002 / took
    return Result("mcap_read", x, "x real", f">= {CSV_READ_TARGET_X:g}x", x >= CSV_READ_TARGET_X,
                  f"{minutes:g} min ({size / 1e6:.0f} MB) in {took:.2f} s ({cpu:.2f} s CPU); message by message "
                  f"{n * 0.002 / one_by_one:.0f}x ({one_by_one:.1f} s); first read of a process (imports) "
                  f"{cold:.2f} s; {_load()}")


BENCHES = {"live_latency_p99": bench_latency, "segmenter_memory": bench_memory, "csv_read": bench_csv_read,
           "mcap_read": bench_mcap_read}
#: heavy benchmarks run only when named with `intap bench --only`
OPTIONAL_BENCHES = {"load": bench_load, "mesh": bench_mesh}

