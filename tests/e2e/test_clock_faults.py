"""One faulty robot/ft sample injected into a live demonstration (issue 19): it costs only itself, and the person
is told.

A live cell over a real Zenoh router: the real simulator, segmenter and graph store (each with its own session,
in threads of this process) and the real viewer (`intap viewer`, a process of its own as deployed: in this
process it shares the interpreter with the others and lags behind the 500 Hz streams at the sim's speed-up).
`intap teach --scenario stamping --seed 3` is run as a person runs it; 12 s (robot time) into the demonstration
a second publisher on `robot/ft` puts one sample 5 s in the past, 1000 s in the future, or at t = 1e9. The
stored graph is the offline segmentation of the real samples (as if the fault had not happened), every service
that orders samples by time rejected and counted that one sample, and `intap teach` said so and how many skills
the store holds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from cli.main import main as intap
from cli.system import SERVICE_CMD
from services.graph_store.service import GraphStoreService, StoreSettings
from services.segmenter.service import DEFAULT_MODEL, SegmenterService
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.losses import loss_counts
from shared.service import alive_services, call
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import free_port, serving
from tests.e2e.demo_recorder import DemoRecorder

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]
#: the injected sample's wrench: no real sample has it (so the recorder below can leave it out)
MARK = [123.0, 456.0, 789.0]
INTO_DEMO_S = 12.0


@dataclass
class Cell:
    settings: SessionSettings
    segmenter: SegmenterService
    args: list[str] = field(default_factory=list)  # the CLI's Zenoh flags


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_settings([endpoint])):
        zs = SessionSettings(mode="client", connect=[endpoint], namespace="intap/clock-faults")
        tmp = tmp_path_factory.mktemp("clock-faults")
        seg = SegmenterService(zs)
        env = {**os.environ, "INTAP_CONNECT": endpoint, "INTAP_MODE": "client", "INTAP_NAMESPACE": zs.namespace}
        with open(tmp / "viewer.log", "wb") as log:
            viewer = subprocess.Popen([*SERVICE_CMD, "viewer", "--viewer", "none", "--save", str(tmp / "live.rrd")],
                                      env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            # the sim streams at twice real time into this process's segmenter and store: any faster, their
            # queues can hold more than the 30 s a health query waits behind them on a loaded machine
            with serving(GraphStoreService(zs, StoreSettings(db=tmp / "graph.db")), seg, SimService(zs, speed=2.0)), \
                    open_session(zs) as s:
                end = time.monotonic() + 60
                while "viewer" not in alive_services(s):
                    assert time.monotonic() < end and viewer.poll() is None, (tmp / "viewer.log").read_text()
                    time.sleep(0.2)
                yield Cell(zs, seg, ["--connect", endpoint, "--namespace", zs.namespace])
        finally:
            viewer.send_signal(signal.SIGTERM)
            viewer.wait(15)


def teach_with(cell: Cell, fault: Callable[[float], float] | None,
               capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    """Run `intap teach --scenario stamping --seed 3`, injecting one robot/ft sample at `fault(t)` (t: the robot's
    time) INTO_DEMO_S into the demonstration; what the person saw, what was stored and segmented."""
    injected: list[float] = []
    with open_session(cell.settings) as s:
        # the injected sample is not part of what the robot measured
        rec = DemoRecorder(s, skip=lambda key, msg: key == keys.ROBOT_FT and msg["f"] == MARK)
        publisher = s.declare_publisher(keys.ROBOT_FT)
        done = threading.Event()

        def inject() -> None:
            while not done.is_set():
                if rec.into_demo(INTO_DEMO_S):
                    t = fault(rec.t)
                    publisher.put(schema.encode(keys.ROBOT_FT, {"t": t, "f": MARK, "tau": [0.0, 0.0, 0.0]}))
                    injected.append(t)
                    return
                time.sleep(0.005)

        injector = threading.Thread(target=inject, daemon=True)
        if fault is not None:
            injector.start()
        time.sleep(0.5)
        before = counters(s)
        capsys.readouterr()
        code = intap(["teach", "--scenario", "stamping", "--seed", "3", *cell.args])
        out = capsys.readouterr().out
        done.set()
        graph = call(s, keys.GRAPH_CURRENT)
        lost = {n: loss_counts(before[n], c) for n, c in counters(s).items()}
        publisher.undeclare()
        rec.close()
    assert code == 0, out
    assert (fault is None) == (not injected), "the fault was not injected"
    demo = next(line.split()[2] for line in out.splitlines() if line.startswith("intap: demonstration "))
    stored = [x for x in graph["skills"] if x["demo_id"] == demo]
    offline = rec.offline(demo, cell.segmenter.model)
    return {"out": out, "stored": stored, "offline": offline, "lost": lost, "injected": injected}


def counters(session: Any) -> dict[str, dict[str, int]]:
    return {n: call(session, keys.service_health(n), timeout=30)["counters"]
            for n in ("segmenter", "graph-store", "viewer")}


def check_stored_as_undisturbed(run: dict[str, Any]) -> None:
    assert [(x["label"], x["t_start"], x["t_end"]) for x in run["stored"]] == [
        (x["label"], x["start"], x["end"]) for x in run["offline"]], run["out"]
    assert f"intap: {len(run['stored'])} skills stored in the task graph\n" in run["out"], run["out"]


def test_undisturbed_demonstration_reports_what_was_stored(cell, capsys, record_property):
    run = teach_with(cell, None, capsys)
    check_stored_as_undisturbed(run)
    assert "rejected" not in run["out"] and all(not lost for lost in run["lost"].values()), run["out"]
    record_property("skills_stored", len(run["stored"]))
    print(f"\nundisturbed: {len(run['stored'])} skills stored\n{run['out']}")


@pytest.mark.parametrize(("name", "fault", "reason"), [
    ("5 s in the past", lambda t: t - 5.0, "time behind the stream's"),
    ("1000 s in the future", lambda t: t + 1000.0, "time far ahead of the stream's"),
    ("t = 1e9", lambda t: 1e9, "time far ahead of the stream's"),
])
def test_one_faulty_sample_is_rejected_counted_and_reported(cell, capsys, record_property, name, fault, reason):
    run = teach_with(cell, fault, capsys)
    check_stored_as_undisturbed(run)
    direction = "behind" if "behind" in reason else "ahead"
    for service, lost in run["lost"].items():  # the same one sample, in every service that orders by time
        assert lost.get(f"rejected.robot/ft.time_{direction}") == 1, (service, lost)
        assert "clock_restarts" not in lost, (service, lost)
    told = [line for line in run["out"].splitlines() if f"1 robot/ft sample rejected: {reason}" in line]
    assert {line.split()[1] for line in told} >= {"segmenter:", "graph-store:", "viewer:"}, run["out"]
    record_property("skills_stored", len(run["stored"]))
    print(f"\n{name}: {len(run['stored'])} skills stored\n{run['out']}")
