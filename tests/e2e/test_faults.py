"""Faults injected into a live cell of real processes (a router and every service, as `intap up` runs them).

- each service killed with SIGKILL while the simulated person teaches, and restarted: the others notice
  through liveliness (their health's `missing`), the system goes on teaching, and no acknowledged edit or
  stored skill is lost;
- a run under CPU load (two burners) is not stopped by the executor's watchdog (the robot is there);
- the sensor stream stopping (the sim frozen with SIGSTOP) during execution: the executor stops the robot
  (its watchdog); the delay from the last `robot/ft` to the stop is measured and reported, not asserted;
- the sim killed in the middle of a demonstration: the segmenter closes that demonstration;
- the router killed and restarted: every service reconnects (Zenoh clients retry their endpoint) and the cell
  works again.
The tests share one cell (module scope) and run in file order; together they take about two minutes.
"""

from __future__ import annotations

import functools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cli.system import SERVICE_CMD
from services.segmenter.service import DEFAULT_MODEL
from shared import keys
from shared.service import RemoteError, alive_services, call, hold_operator_token, subscribe_valid
from shared.session import SessionSettings, open_session
from tests.conftest import free_port, stop_processes, wait_for

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]
NAMESPACE = "intap/faults"
SERVICES = ("sim", "segmenter", "graph-store", "executor", "gui")
#: who watches whom (Service.watch_services): the observers that must report a missing service
OBSERVERS = {"sim": ("executor", "gui"), "graph-store": ("executor", "gui"), "segmenter": ("gui",),
             "executor": ("gui",), "gui": ()}
#: a short demonstration (about 10 s of wall time at --speed 2)
STARTED = ("running", "error")  # an execution that ran, or stopped at once
TEACH = {"scenario": "stamping-incorrect", "pause": 0.3, "duration": 0.6}


class Cell:
    """The processes of one cell: `intap router` and each service, restartable; a client session."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.env = {**os.environ, "INTAP_CONNECT": self.endpoint, "INTAP_MODE": "client",
                    "INTAP_NAMESPACE": NAMESPACE}
        self.args = {"router": ["router", "--listen", self.endpoint], "sim": ["sim", "--speed", "2"],
                     "segmenter": ["segmenter"], "graph-store": ["graph-store", "--db", str(tmp / "graph.db")],
                     "executor": ["executor"], "gui": ["gui", "--port", str(free_port())]}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.session: Any = None
        self.events: list[str] = []
        self.down: dict[str, list[float]] = {}  # service -> [killed, back] monotonic times

    def start(self, name: str) -> None:
        log = open(self.tmp / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([*SERVICE_CMD, "-v", *self.args[name]], env=self.env, stdout=log,
                                            stderr=subprocess.STDOUT)
        log.close()

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        p.send_signal(sig)
        if sig in (signal.SIGKILL, signal.SIGTERM):
            p.wait(15)
        self.events.append(f"{time.monotonic():.3f} {signal.Signals(sig).name} {name}")

    def alive(self) -> set[str]:
        return set(alive_services(self.session, 0.5))

    def health(self, name: str) -> dict[str, Any]:
        return call(self.session, keys.service_health(name), timeout=3.0)

    def stop_all(self) -> None:
        stop_processes(self.procs.values())

    def log_tail(self, name: str, n: int = 3000) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace")[-n:] if path.exists() else ""


#: wait_for where a query to a service being killed or restarted fails for a while: that counts as "not yet"
wait = functools.partial(wait_for, every=0.2, ignore=(RemoteError,))


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    c = Cell(tmp_path_factory.mktemp("faults"))
    try:
        c.start("router")
        wait(lambda: _port_open(c.endpoint), 30, "the router to listen")
        for name in SERVICES:
            c.start(name)
        with open_session(SessionSettings(mode="client", connect=[c.endpoint], namespace=NAMESPACE)) as s:
            c.session = s
            wait(lambda: set(SERVICES) <= c.alive(), 90, "every service up")
            yield c
    finally:
        c.stop_all()


def _port_open(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as sock:
        return sock.connect_ex((host, int(port))) == 0


class Teacher:
    """Lets the simulated person demonstrate one demonstration after another (new seeds) in a thread."""

    def __init__(self, cell: Cell, seed: int) -> None:
        self.cell = cell
        self.seed = seed
        self.results: list[tuple[int, str]] = []  # (seed, demo_id or "error: ...")
        self.spans: list[tuple[float, float]] = []  # (start, end) monotonic time of each result
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            start = time.monotonic()
            try:
                reply = call(self.cell.session, keys.SIM_TEACHER, {**TEACH, "seed": self.seed}, timeout=120)
                self.results.append((self.seed, reply["demo_id"]))
            except RemoteError as e:
                self.results.append((self.seed, f"error: {e}"))
                time.sleep(0.5)
            self.spans.append((start, time.monotonic()))
            self.seed += 1

    def __enter__(self) -> Teacher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(150)


def stored(cell: Cell) -> dict[str, Any]:
    return call(cell.session, keys.GRAPH_CURRENT, timeout=5.0)


def graph_with(cell: Cell, demo_id: str) -> dict[str, Any] | None:
    """The stored graph if it holds skills of `demo_id`, else None."""
    graph = stored(cell)
    return graph if demo_id in {s["demo_id"] for s in graph["skills"]} else None


def skill_set(graph: dict[str, Any]) -> set[tuple[str, str]]:
    return {(s["id"], s["label"]) for s in graph["skills"]}


def kill_and_restart(cell: Cell, name: str) -> dict[str, float]:
    """SIGKILL `name`; check liveliness and the observers see it go and come back; return the delays (s)."""
    t0 = time.monotonic()
    cell.kill(name)
    cell.down.setdefault(name, []).append(t0)
    wait(lambda: name not in cell.alive(), 5, f"{name}'s liveliness token to go")
    gone = time.monotonic() - t0
    for obs in OBSERVERS[name]:
        wait(lambda o=obs: name in cell.health(o)["missing"], 15, f"{obs} to report {name} missing")
    reported = time.monotonic() - t0
    cell.start(name)
    wait(lambda: name in cell.alive(), 90, f"{name} to come back")
    back = time.monotonic() - t0
    cell.down[name].append(time.monotonic())
    for obs in OBSERVERS[name]:
        wait(lambda o=obs: name not in cell.health(o)["missing"], 15, f"{obs} to see {name} back")
    return {"token_gone_s": gone, "reported_missing_s": reported, "back_s": back}


def test_each_service_killed_mid_teaching_and_restarted(cell: Cell, record_property: Any) -> None:
    # a first demonstration without faults, and an acknowledged edit on it
    reply = call(cell.session, keys.SIM_TEACHER, {**TEACH, "seed": 1}, timeout=120)
    graph = wait(lambda: (g := stored(cell))["skills"] and g, 30, "the first demonstration stored")
    assert {s["demo_id"] for s in graph["skills"]} == {reply["demo_id"]}
    index = next(i for i, s in enumerate(graph["skills"]) if s["label"] == "press")
    ack = call(cell.session, keys.edit("relabel"), {"index": index, "label": "slide", "id": "fault-edit-1"})
    assert ack["ok"] and ack["rev"] > graph["rev"]
    acked = stored(cell)
    assert acked["rev"] == ack["rev"] and acked["skills"][index]["label"] == "slide"

    delays = {}
    with Teacher(cell, seed=10) as teacher:
        wait(lambda: cell.health("segmenter")["recording"], 30, "the segmenter to record a demonstration")
        for name in ("graph-store", "executor", "gui", "segmenter"):
            before = stored(cell)
            delays[name] = kill_and_restart(cell, name)
            after = stored(cell)
            # nothing stored is lost: every skill (id, label) there before is there after, at a rev not older
            assert skill_set(before) <= skill_set(after) and after["rev"] >= before["rev"], name
            assert (acked["skills"][index]["id"], "slide") in skill_set(after)
        done = len(teacher.results)
        wait(lambda: len(teacher.results) >= done + 1, 120, "one more demonstration after the restarts")
    # the system went on: a demonstration that ran entirely after the last restart is stored
    last_seed, last_demo = teacher.results[-1]
    assert not last_demo.startswith("error"), teacher.results
    final = wait(lambda: graph_with(cell, last_demo), 30, f"demonstration {last_demo} stored")
    assert skill_set(acked) <= skill_set(final)
    demos = {s["demo_id"] for s in final["skills"]}
    # every demonstration taught while the segmenter ran is stored; one it was killed during is lost with its
    # in-memory segmentation (the graph store keeps its samples until `keep_unfinished_s`)
    killed, back = cell.down["segmenter"]
    lost = [d for (_, d), (a, b) in zip(teacher.results, teacher.spans, strict=True) if d not in demos]
    assert all(a < back and b > killed for (_, d), (a, b) in zip(teacher.results, teacher.spans, strict=True)
               if d in lost), (lost, teacher.results, teacher.spans, cell.down)
    record_property("demonstrations_lost_in_flight", lost)
    record_property("kill_delays", delays)
    record_property("demonstrations", teacher.results)
    record_property("stored_demos", sorted(demos))
    print(f"\nkill/restart delays: {delays}\nteaching during the faults: {teacher.results}\n"
          f"stored demonstrations: {sorted(demos)}; lost in flight (segmenter killed during them): {lost}")


def remove_skills_without_data(cell: Cell) -> list[str]:
    """Remove (acknowledged edits) the stored skills that have no samples, which the executor cannot learn:
    a demonstration the graph store joined late (it was restarted during it) has them; return their ids."""
    removed = []
    graph = stored(cell)
    for i in reversed(range(len(graph["skills"]))):
        if not call(cell.session, keys.skill(i), {"rev": graph["rev"]}, timeout=10)["has_data"]:
            removed.append(graph["skills"][i]["id"])
            graph = {**graph, "rev": call(cell.session, keys.edit("remove"), {"index": i})["rev"]}
    return removed


def test_a_run_under_cpu_load_is_not_stopped_by_the_watchdog(cell: Cell, record_property: Any) -> None:
    """The last demonstration's skills executed while two CPU burners load the machine: the robot is there,
    so the watchdog never stops the run (it judges the robot by its stream over this process's running time
    and by its token, not by how this process is scheduled); the longest silence it counted is reported."""
    remove_skills_without_data(cell)
    graph = stored(cell)
    last_demo = graph["skills"][-1]["demo_id"]
    first = next(s["index"] for s in graph["skills"] if s["demo_id"] == last_demo)
    status: list[dict[str, Any]] = []
    sub = subscribe_valid(cell.session, keys.EXECUTOR_STATUS, status.append)
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        wait(lambda: cell.health("executor")["state"] not in ("learning", "running"), 20, "the executor ready")
        with hold_operator_token(cell.session, "faults") as operator:
            call(cell.session, keys.EXECUTOR_RUN, {"from_index": first, "operator": operator}, timeout=10)
            end = wait(lambda: next((m for m in status if m["state"] in ("done", "error", "idle")), None), 300,
                       "the run to end")
        load = os.getloadavg()[0]
    finally:
        for b in burners:
            b.kill()
            b.wait()
        sub.undeclare()
    silence = cell.health("executor")["robot_silence_max_s"]
    record_property("load_run_end", end)
    record_property("longest_robot_silence_s", silence)
    print(f"\nrun of skills {first}.. under two CPU burners (load {load:.1f}): {end['state']} "
          f"({end.get('message', '')}); longest robot silence counted {silence:.3f} s")
    assert "stopped answering" not in end.get("message", ""), end
    assert end["state"] == "done", end


def test_sensor_stream_stops_during_execution(cell: Cell, record_property: Any) -> None:
    """The sim frozen mid-execution (its process stopped, its token still there until the link's lease ends):
    the executor must stop the robot (hold) after its watchdog's silence.

    On a loaded machine another limit may also stop the run by itself before the freeze: such a run is counted
    and retried, up to three times.
    """
    ft_times: list[float] = []
    cmds: list[tuple[float, dict[str, Any]]] = []
    status: list[tuple[float, dict[str, Any]]] = []
    subs = [subscribe_valid(cell.session, keys.ROBOT_FT, lambda m: ft_times.append(time.monotonic())),
            subscribe_valid(cell.session, keys.ROBOT_CMD, lambda m: cmds.append((time.monotonic(), m))),
            subscribe_valid(cell.session, keys.EXECUTOR_STATUS, lambda m: status.append((time.monotonic(), m)))]
    spontaneous = 0
    without_data = remove_skills_without_data(cell)
    with hold_operator_token(cell.session, "faults") as operator:
        try:
            for _attempt in range(3):
                wait(lambda: not cell.health("executor")["missing"] and cell.health("executor")["state"] not in
                     ("learning", "running"), 20, "the executor ready")
                t_run = time.monotonic()
                call(cell.session, keys.EXECUTOR_RUN, {"from_index": 0, "operator": operator}, timeout=10)
                running = wait(lambda t0=t_run: next((t for t, m in status if t > t0 and m["state"] in STARTED), None),
                               120, "the execution to start")
                wait(lambda t0=running: sum(t > t0 for t, _ in cmds) > 20 or status[-1][1]["state"] == "error", 10,
                     "commands to flow")
                if status[-1][1]["state"] != "error":
                    cell.kill("sim", signal.SIGSTOP)
                    t_stop = time.monotonic()
                    try:
                        stopped = wait(lambda t0=t_stop: next(
                            (t for t, m in status if t > t0 and m["state"] == "error"), None), 10,
                            "the executor to stop on the missing stream")
                    finally:
                        cell.kill("sim", signal.SIGCONT)
                    break
                spontaneous += 1  # the watchdog (or another limit) tripped before the freeze
            else:
                pytest.fail(f"the execution never ran long enough to freeze the sim: {[m for _, m in status][-3:]}")
        finally:
            for sub in subs:
                sub.undeclare()
    last_ft = max(t for t in ft_times if t <= stopped)
    message = next(m for t, m in status if t == stopped).get("message", "")
    # the stream's silence, or (if this process's running time counts it more slowly than the link's 2 s lease)
    # the token: both say what was seen of the stream
    assert message.startswith("the robot stopped answering: "), message
    assert "the last robot/ft at robot time " in message and "service/sim" in message, message
    after = [t for t, _ in cmds if t > stopped + 0.05]
    # the hold command is the last one: nothing moves the robot after the stop
    assert not after, f"{len(after)} robot/cmd after the stop"
    last_cmd = max(t for t, _ in cmds)
    delay_ms = (stopped - last_ft) * 1000
    record_property("watchdog_delay_ms", round(delay_ms, 1))
    record_property("spontaneous_stops", spontaneous)
    record_property("skills_stored_without_data", without_data)
    print(f"\nlast robot/ft -> executor stop (status error): {delay_ms:.1f} ms; last robot/ft -> last robot/cmd "
          f"(the hold): {(last_cmd - last_ft) * 1000:.1f} ms; spontaneous stops before the freeze: {spontaneous}; "
          f"skills without samples removed first: {without_data}; the stop said: {message[:160]}")
    wait(lambda: cell.health("sim") and "sim" not in cell.health("executor")["missing"], 15, "the sim back")


def test_sim_killed_mid_demonstration_segmenter_closes_it(cell: Cell) -> None:
    """The stream of a demonstration stops for good: the segmenter closes it, and the next one is stored."""
    done: list[Any] = []
    th = threading.Thread(target=lambda: done.append(_teach_once(cell, 40)), daemon=True)
    th.start()
    try:
        wait(lambda: cell.health("segmenter")["recording"], 30, "the segmenter to record")
        killed = cell.health("segmenter")["demo_id"]
        time.sleep(2.0)
        cell.kill("sim")
    finally:
        if cell.procs["sim"].poll() is not None:
            cell.start("sim")
    wait(lambda: "sim" in cell.alive(), 90, "the sim to come back")
    th.join(130)
    assert done and str(done[0]).startswith("error"), done  # the demonstration in flight failed
    # the demonstration whose stream stopped for good is closed, and the next one is segmented and stored
    # (the segmenter's --stream-timeout is 10 s)
    wait(lambda: (h := cell.health("segmenter"))["demo_id"] != killed or not h["recording"], 20,
         f"the segmenter to close {killed}")
    demo = _teach_once(cell, 41)
    assert not str(demo).startswith("error"), demo
    wait(lambda: graph_with(cell, demo), 30, f"demonstration {demo} stored")


def _teach_once(cell: Cell, seed: int) -> str:
    try:
        return call(cell.session, keys.SIM_TEACHER, {**TEACH, "seed": seed}, timeout=120)["demo_id"]
    except RemoteError as e:
        return f"error: {e}"


def test_router_restarted_services_reconnect(cell: Cell, record_property: Any) -> None:
    before = stored(cell)
    t0 = time.monotonic()
    cell.kill("router")
    time.sleep(1.0)
    cell.start("router")
    wait(lambda: _port_open(cell.endpoint), 30, "the router to listen again")
    wait(lambda: set(SERVICES) <= cell.alive(), 60, "every service to reconnect")  # (the text says who not)
    reconnect_s = time.monotonic() - t0
    # the cell works again: streams, queries, health, an edit
    got: list[float] = []
    sub = subscribe_valid(cell.session, keys.ROBOT_FT, lambda m: got.append(m["t"]))
    wait(lambda: len(got) > 50, 10, "robot/ft streaming again")
    sub.undeclare()
    assert skill_set(before) <= skill_set(stored(cell))
    for name in SERVICES:
        assert cell.health(name)["name"] == name
    # the watchers saw the tokens go with the router and come back: nobody reports a service missing
    for obs in ("executor", "gui"):
        wait(lambda o=obs: not cell.health(o)["missing"], 15, f"{obs} to see every service again")
    reply = call(cell.session, keys.edit("undo"), {"id": "fault-undo-after-router"})
    assert reply["ok"]
    record_property("router_reconnect_s", round(reconnect_s, 1))
    print(f"\nrouter killed and restarted: every service back after {reconnect_s:.1f} s")
