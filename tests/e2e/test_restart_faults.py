"""A service killed in the middle of a demonstration and restarted (issue 19): the demonstration is stored as if
nothing had happened, or the person is told exactly what is missing.

A live cell over a real Zenoh router: the real simulator at twice real time (in this process), the segmenter
and the graph store as processes of their own (as `intap up` runs them), so that they can be killed with
SIGKILL. `intap teach --scenario stamping --seed 3` is run as a person runs it; 12 s (robot time) into the
demonstration one of the two is killed and started again at once (a restart takes a few seconds: start-up,
model). The restarted service hears of the demonstration from the periodic `teach/state` (whose `t_start` says
where it began) and asks the other for the samples it missed (`teach/samples/<service>`). The oracle is the
offline segmentation of the robot's own messages of the demonstration, recorded by the test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from cli.main import main as intap
from cli.system import SERVICE_CMD
from services.segmenter.model import load_model
from services.segmenter.service import DEFAULT_MODEL
from services.sensor_sim.service import SimService
from shared import keys
from shared.service import RemoteError, alive_services, call, subscribe_valid
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import free_port, serving, stop_processes
from tests.e2e.demo_recorder import DemoRecorder

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]
INTO_DEMO_S = 12.0
#: skill boundaries of the resumed demonstration against the offline segmentation of the same samples (s): the
#: online core takes the replayed samples in a different arrival order across streams than live ones
BOUNDARY_TOLERANCE_S = 0.05


@dataclass
class Cell:
    settings: SessionSettings
    tmp: Path
    env: dict[str, str]
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    args: list[str] = field(default_factory=list)  # the CLI's Zenoh flags

    def start(self, name: str) -> None:
        argv = {"segmenter": ["segmenter"], "graph-store": ["graph-store", "--db", str(self.tmp / "graph.db")]}
        with open(self.tmp / f"{name}.log", "ab") as log:
            self.procs[name] = subprocess.Popen([*SERVICE_CMD, "-v", *argv[name]], env=self.env, stdout=log,
                                                stderr=subprocess.STDOUT)

    def kill(self, name: str) -> None:
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(10)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-4000:]


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_settings([endpoint])):
        zs = SessionSettings(mode="client", connect=[endpoint], namespace="intap/restart-faults")
        tmp = tmp_path_factory.mktemp("restart-faults")
        env = {**os.environ, "INTAP_CONNECT": endpoint, "INTAP_MODE": "client", "INTAP_NAMESPACE": zs.namespace}
        cell = Cell(zs, tmp, env, args=["--connect", endpoint, "--namespace", zs.namespace])
        try:
            for name in ("segmenter", "graph-store"):
                cell.start(name)
            with serving(SimService(zs, speed=2.0)), open_session(zs) as s:
                wait_for_services(cell, s)
                yield cell
        finally:
            stop_processes(cell.procs.values())


def wait_for_services(cell: Cell, s: Any, timeout: float = 90.0) -> None:
    end = time.monotonic() + timeout
    while not {"segmenter", "graph-store", "sim"} <= set(alive_services(s)):
        for name, p in cell.procs.items():
            assert p.poll() is None, f"{name} exited:\n{cell.log(name)}"
        assert time.monotonic() < end, "the services did not come up"
        time.sleep(0.2)


def teach_with_restart(cell: Cell, victim: str | None, capsys: pytest.CaptureFixture[str],
                       order: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run `intap teach --scenario stamping --seed 3`; INTO_DEMO_S (robot time) into the demonstration, kill
    `victim` and start it again (or kill each of `order`, then start them in that order, each once the one
    before has joined the demonstration). What the person saw, what was stored, what the offline segmenter makes
    of the robot's own messages of the demonstration, and the graph/final the segmenter published."""
    finals: list[dict[str, Any]] = []
    state: dict[str, Any] = {}
    restarted = threading.Event()

    with open_session(cell.settings) as s:
        rec = DemoRecorder(s)
        final_sub = subscribe_valid(s, keys.GRAPH_FINAL, finals.append)

        taught = threading.Event()  # the teach command has returned: the restart gives up

        def restart() -> None:
            try:
                kill_and_restart()
            except Exception as e:  # said by the test's own thread, below
                state["not_joined"] = f"the restart failed: {type(e).__name__}: {e}"

        def kill_and_restart() -> None:
            while not rec.into_demo(INTO_DEMO_S):
                if taught.is_set():
                    return
                time.sleep(0.005)
            state["killed_at"] = rec.t
            for name in order or (victim,):
                cell.kill(name)
            for name in order or (victim,):
                cell.start(name)
                end = time.monotonic() + 60
                while not call_or_none(s, name).get("recording"):
                    if taught.is_set() or time.monotonic() > end:
                        state["not_joined"] = f"{name} did not join the demonstration:\n{cell.log(name)}"
                        return
                    time.sleep(0.1)
            wait_for_services(cell, s)
            state["back_at"] = rec.t
            restarted.set()

        # the restart runs beside the teach command and reports through `state`: it never raises in its thread,
        # and it has ended before this session closes
        killer = threading.Thread(target=restart, daemon=True)
        if victim is not None or order:
            killer.start()
        time.sleep(0.5)
        capsys.readouterr()
        code = intap(["teach", "--scenario", "stamping", "--seed", "3", *cell.args])
        out = capsys.readouterr().out
        taught.set()
        if killer.is_alive():
            killer.join(90)
        graph = call(s, keys.GRAPH_CURRENT)
        demo = next((line.split()[2] for line in out.splitlines() if line.startswith("intap: demonstration ")), None)
        data = {}
        for i, x in enumerate(graph["skills"]):
            if x["demo_id"] == demo:
                data[i] = call(s, keys.skill(i), {"rev": graph["rev"]}, timeout=10)["has_data"]
        health = {n: call(s, keys.service_health(n), timeout=30)["counters"] for n in ("segmenter", "graph-store")}
        rec.close()
        final_sub.undeclare()
    assert code == 0, out
    assert "not_joined" not in state, state["not_joined"]
    assert not (victim or order) or restarted.is_set(), f"{victim or order} not restarted during the demonstration"
    stored = [x for x in graph["skills"] if x["demo_id"] == demo]
    offline = rec.offline(demo, load_model(DEFAULT_MODEL))
    final = next(f for f in finals if f["demo_id"] == demo)
    return {"out": out, "stored": stored, "offline": offline, "final": final, "has_data": data, "health": health,
            "killed_at": state.get("killed_at"), "back_at": state.get("back_at"), "t0": rec.span(demo)[0]}


def call_or_none(s: Any, name: str) -> dict[str, Any]:
    """The health of `name`, or {} while it does not answer (starting up)."""
    try:
        return call(s, keys.service_health(name), timeout=2.0)
    except RemoteError:
        return {}


def check_as_undisturbed(run: dict[str, Any]) -> None:
    stored = [(x["label"], x["t_start"], x["t_end"]) for x in run["stored"]]
    offline = [(x["label"], x["start"], x["end"]) for x in run["offline"]]
    assert [x[0] for x in stored] == [x[0] for x in offline], (stored, offline, run["out"])
    for (_, a0, a1), (_, b0, b1) in zip(stored, offline, strict=True):
        assert abs(a0 - b0) <= BOUNDARY_TOLERANCE_S and abs(a1 - b1) <= BOUNDARY_TOLERANCE_S, (stored, offline)
    assert f"intap: {len(run['stored'])} skills stored in the task graph\n" in run["out"], run["out"]
    assert all(run["has_data"].values()), f"stored skills without samples: {run['has_data']}"
    assert not [w for w in run["final"].get("warnings", []) if "missing" in w], run["final"]


def test_undisturbed_demonstration(cell, capsys, record_property):
    run = teach_with_restart(cell, None, capsys)
    check_as_undisturbed(run)
    record_property("skills_stored", len(run["stored"]))
    print(f"\nundisturbed: {len(run['stored'])} skills stored")


def test_segmenter_killed_mid_demonstration_resumes_it_from_the_stores_copy(cell, capsys, record_property):
    run = teach_with_restart(cell, "segmenter", capsys)
    gap = run["back_at"] - run["killed_at"]
    assert gap > 2.0, f"the segmenter was back after {gap:.2f} s of robot time: within its pre-roll, no test"
    check_as_undisturbed(run)
    assert run["health"]["segmenter"].get("demos_resumed") == 1, run["health"]["segmenter"]
    record_property("skills_stored", len(run["stored"]))
    record_property("robot_time_down_s", gap)
    print(f"\nsegmenter killed at t0+{run['killed_at'] - run['t0']:.1f} s, back {gap:.1f} s (robot time) later: "
          f"{len(run['stored'])} skills stored, as the offline segmentation of the same samples")


def test_graph_store_killed_mid_demonstration_fills_in_from_the_segmenters_copy(cell, capsys, record_property):
    run = teach_with_restart(cell, "graph-store", capsys)
    check_as_undisturbed(run)
    assert run["health"]["graph-store"].get("demos_filled") == 1, run["health"]["graph-store"]
    record_property("skills_stored", len(run["stored"]))
    print(f"\ngraph store killed at t0+{run['killed_at'] - run['t0']:.1f} s, back "
          f"{run['back_at'] - run['killed_at']:.1f} s later: {len(run['stored'])} skills stored, each with its "
          "samples")


def test_a_span_nobody_held_is_named_in_the_graph_and_told_to_the_person(cell, capsys, record_property):
    """The graph store and the segmenter are both killed; the store comes back, then the segmenter: nobody holds
    what they missed. The graph is segmented from where the segmenter came back, graph/final names the missing
    span, `intap teach` prints it, and the store counts the stored skills that have no samples."""
    run = teach_with_restart(cell, None, capsys, order=("graph-store", "segmenter"))
    missing = [w for w in run["final"].get("warnings", []) if "missing" in w]
    assert len(missing) == 1 and f"t={run['t0']:.3f}.." in missing[0], run["final"]
    assert f"segmenter: {missing[0]}" in run["out"], run["out"]
    assert run["health"]["segmenter"].get("demos_missing_start") == 1, run["health"]["segmenter"]
    assert run["stored"] and run["stored"][0]["t_start"] > run["killed_at"], "segmented from where it came back"
    without = [i for i, ok in run["has_data"].items() if not ok]
    assert run["health"]["graph-store"].get("skills_without_samples", 0) == len(without), run["health"]
    record_property("warning", missing[0])
    print(f"\nnobody held the start: graph/final says {missing[0]!r}; {len(run['stored'])} skills stored, "
          f"{len(without)} without samples")
