"""InTAP over a mesh of three Zenoh routers (docs/topology.md): two cells on different routers, the operator's page on
a third, the middle router restarted while both cells are being taught.

Real processes as on a plant: `intap router --config deploy/zenoh/mesh/router-X.json5` three times (on free loopback
ports given by flags, the files' other settings kept), linked in a line A - B - C (B, the middle, dials out to A and
C); cell `intap/cell0` (sim, segmenter, graph store) on A, cell `intap/cell1` on B, the page's service (`intap gui`,
cell 0's page) and the `intap status` / `intap graph show` clients on C. What is checked is correctness, never a
time: a demonstration taught at A is stored and visible from C (status, graph show, the page's revision); with B
SIGKILLed and started again in the middle of a demonstration on each cell, cell 0's demonstration (every service of
it on A) is stored whole, nothing stored before on either cell is lost, every service of both cells is seen from C
again (B's own clients reconnect, A's tokens come back through B), and the next demonstration of each cell is stored
and reaches the page. What the restart cost (how long, which samples C and cell 1 missed, what became of cell 1's
demonstration in flight) is measured and reported (`-s` prints it), not asserted. The latency across the mesh is
`intap bench --only mesh`'s.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cli.system import SERVICE_CMD
from services.segmenter.service import DEFAULT_MODEL
from shared import keys, schema
from shared.service import RemoteError, call
from shared.session import SessionSettings, _listening, open_session
from tests.conftest import REPO, free_port, stop_processes
from tests.e2e.test_faults import TEACH, wait

MESH = REPO / "deploy" / "zenoh" / "mesh"
CELLS = {"intap/cell0": "A", "intap/cell1": "B"}  # each cell's services and the router they use
CELL_SERVICES = ("sim", "segmenter", "graph-store")


class Mesh:
    """Three `intap router` processes in a line A - B - C, and the services of the cells and of the page."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.ends = {r: f"tcp/127.0.0.1:{free_port()}" for r in "ABC"}
        self.args: dict[str, list[str]] = {}
        for r in "ABC":
            links = [a for e in (self.ends["A"], self.ends["C"]) for a in ("--connect", e)] if r == "B" else []
            self.args[f"router-{r}"] = ["router", "--config", str(MESH / f"router-{r.lower()}.json5"),
                                        "--listen", self.ends[r], *links]
        for i, (ns, r) in enumerate(CELLS.items()):
            flags = ["--namespace", ns, "--connect", self.ends[r]]
            # cell 0 at twice real time (shorter demonstrations); cell 1, on the router restarted, at real time
            # as a robot is: its clock runs on through the outage as a real one does (an outage of more than 10 s
            # of robot time reads as a restart of the robot's clock: docs/contract-extensions.md, "Clocks")
            self.args[f"{ns}/sim"] = ["sim", "--speed", "2" if r == "A" else "1", "--seed", str(i), *flags]
            self.args[f"{ns}/segmenter"] = ["segmenter", *flags]
            self.args[f"{ns}/graph-store"] = ["graph-store", "--db", str(tmp / f"graph{i}.db"), *flags]
        self.gui_port = free_port()
        self.args["gui"] = ["gui", "--port", str(self.gui_port), "--namespace", "intap/cell0",
                            "--connect", self.ends["C"]]
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str) -> None:
        with open(self.tmp / f"{name.replace('/', '_')}.log", "ab") as log:
            self.procs[name] = subprocess.Popen([*SERVICE_CMD, "-v", *self.args[name]], stdout=log,
                                                stderr=subprocess.STDOUT)

    def stop_all(self) -> None:
        stop_processes(self.procs.values())

    def session(self, router: str, namespace: str = "") -> Any:
        return open_session(SessionSettings(mode="client", connect=[self.ends[router]], namespace=namespace))

    def intap(self, *argv: str) -> subprocess.CompletedProcess[str]:
        """An `intap` command line as the operator runs it on C's side."""
        return subprocess.run([*SERVICE_CMD, *argv, "--connect", self.ends["C"]], capture_output=True, text=True,
                              timeout=120)


def tokens(session: Any) -> set[str]:
    """Every service token the session sees (keys without the leading `intap/`), across cells."""
    return {str(r.ok.key_expr).removeprefix("intap/") for r in session.liveliness().get("intap/**/service/*",
                                                                                        timeout=1.0)
            if r.ok is not None}


EVERYONE = {f"{ns.removeprefix('intap/')}/service/{s}" for ns in CELLS for s in CELL_SERVICES} | {
    "cell0/service/gui"}


def watch(session: Any, ns: str, key: str, on_msg: Any) -> Any:
    """`on_msg(msg)` for each valid payload on cell `ns`'s `key`, on a session without a namespace."""
    def on_sample(sample: Any) -> None:
        try:
            on_msg(schema.decode(key, sample.payload.to_bytes()))
        except schema.SchemaError:
            pass
    return session.declare_subscriber(f"{ns}/{key}", on_sample)


def graph(session: Any, ns: str) -> dict[str, Any]:
    return call(session, f"{ns}/{keys.GRAPH_CURRENT}", timeout=10.0)


def graph_with(session: Any, ns: str, demo: str) -> dict[str, Any] | None:
    """The stored graph of `ns` if it holds skills of `demo`, else None."""
    g = graph(session, ns)
    return g if demo in demos(g) else None


def skill_set(g: dict[str, Any]) -> set[tuple[str, str, str]]:
    return {(s["id"], s["label"], s["demo_id"]) for s in g["skills"]}


def demos(g: dict[str, Any]) -> set[str]:
    return {s["demo_id"] for s in g["skills"]}


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mesh]:
    m = Mesh(tmp_path_factory.mktemp("mesh"))
    try:
        for r in "AC":
            m.start(f"router-{r}")
        wait(lambda: _listening(m.ends["A"]) and _listening(m.ends["C"]), 60, "routers A and C to listen")
        m.start("router-B")
        wait(lambda: _listening(m.ends["B"]), 60, "router B to listen")
        for name in m.args:
            if not name.startswith("router-"):
                m.start(name)
        yield m
    finally:
        m.stop_all()


class Teach(threading.Thread):
    """The simulated person of cell `ns` demonstrates once (asked through `session`): its demo_id, or the error."""

    def __init__(self, session: Any, ns: str, seed: int, timeout: float = 150.0) -> None:
        super().__init__(daemon=True)
        self.session, self.ns, self.seed, self.timeout = session, ns, seed, timeout
        self.result = ""

    def run(self) -> None:
        try:
            self.result = str(call(self.session, f"{self.ns}/{keys.SIM_TEACHER}", {**TEACH, "seed": self.seed},
                                   timeout=self.timeout)["demo_id"])
        except RemoteError as e:
            self.result = f"error: {e}"


def teach_both(sessions: dict[str, Any], seed: int) -> dict[str, str]:
    """Each cell demonstrates once, at the same time, asked through `sessions[ns]`; their demo_ids."""
    threads = [Teach(sessions[ns], ns, seed) for ns in CELLS]
    for th in threads:
        th.start()
    for th in threads:
        th.join(160)
    return {th.ns: th.result for th in threads}


def test_mesh_configs_form_a_line_on_loopback() -> None:
    """The shipped configs load as Zenoh router configs, listen on loopback only, find nobody by scouting, and
    link A - B - C with B dialling out (what docs/topology.md and the live test below rely on)."""
    files = {r: MESH / f"router-{r.lower()}.json5" for r in "ABC"}
    assert sorted(p.name for p in MESH.glob("*.json5")) == sorted(p.name for p in files.values())
    resolved = {r: SessionSettings(config_file=str(f), mode="router").resolved() for r, f in files.items()}
    for r, f in files.items():
        conf = zenoh.Config.from_file(str(f))
        assert json.loads(conf.get_json("mode")) == "router", f
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False, f
        assert json.loads(conf.get_json("timestamping/enabled")) == {"router": True, "peer": True, "client": True}
        assert [e.startswith("tcp/127.0.0.1:") for e in resolved[r].listen] == [True], (f, resolved[r].listen)
    assert len({resolved[r].listen[0] for r in "ABC"}) == 3
    assert resolved["A"].connect == [] and resolved["C"].connect == []
    assert resolved["B"].connect == [resolved["A"].listen[0], resolved["C"].listen[0]]


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")
def test_taught_at_a_stored_and_seen_from_c_across_a_restart_of_b(mesh: Mesh, record_property: Any) -> None:
    with mesh.session("C") as at_c, mesh.session("A") as at_a, mesh.session("B") as at_b:
        wait(lambda: EVERYONE <= tokens(at_c), 150, "every service of both cells and the page seen from C")
        # ---- a demonstration on each cell, asked from C (the query crosses B; cell 0's also A) ----
        first = teach_both({ns: at_c for ns in CELLS}, seed=1)
        assert not any(d.startswith("error") for d in first.values()), first
        stored = {ns: wait(lambda ns=ns: graph_with(at_c, ns, first[ns]), 60,
                           f"{first[ns]} stored in {ns}, read from C") for ns in CELLS}
        # `intap status` and `intap graph show` on C's side, as the operator runs them
        status = mesh.intap("status", "--json", "--namespace", "intap/cell0")
        assert status.returncode == 0, status.stderr
        assert {"sim", "segmenter", "graph-store", "gui"} <= set(json.loads(status.stdout)["alive"]), status.stdout
        show = mesh.intap("graph", "show", "--namespace", "intap/cell0")
        assert show.returncode == 0, show.stderr
        assert first["intap/cell0"] in show.stdout and f"{len(stored['intap/cell0']['skills'])} skills" in show.stdout
        # the page (its service on C) shows cell 0's stored graph
        wait(lambda: call(at_c, "intap/cell0/" + keys.service_health("gui"), timeout=5)["rev"]
             == stored["intap/cell0"]["rev"], 30, "the page on C to show the stored graph")

        # ---- B restarted in the middle of a demonstration on each cell ----
        # each cell's demonstration asked from its own router (the person at the robot), so that its reply does
        # not depend on B; what reaches C of cell 0's robot/ft, and of cell 1's at A, is counted
        seen: dict[str, list[float]] = {"cell0 at A": [], "cell0 at C": [], "cell1 at A": []}
        finals: list[dict[str, Any]] = []
        subs = [watch(at_a, "intap/cell0", keys.ROBOT_FT, lambda m: seen["cell0 at A"].append(m["t"])),
                watch(at_c, "intap/cell0", keys.ROBOT_FT, lambda m: seen["cell0 at C"].append(m["t"])),
                watch(at_a, "intap/cell1", keys.ROBOT_FT, lambda m: seen["cell1 at A"].append(m["t"])),
                *(watch(at_c, ns, keys.GRAPH_FINAL, finals.append) for ns in CELLS)]
        # (cell 1's reply goes through B: a restarted B knows nothing of the query, so it may never come)
        threads = {"intap/cell0": Teach(at_a, "intap/cell0", 2), "intap/cell1": Teach(at_b, "intap/cell1", 2, 60)}
        for th in threads.values():
            th.start()
        health = {ns: f"{ns}/{keys.service_health('segmenter')}" for ns in CELLS}
        in_flight = {ns: wait(lambda ns=ns, s=s: (h := call(s, health[ns], timeout=5))["recording"] and h["demo_id"],
                              60, f"{ns}'s segmenter to record")
                     for ns, s in (("intap/cell0", at_a), ("intap/cell1", at_b))}
        time.sleep(1.0)  # into the demonstration
        t0 = time.monotonic()
        mesh.procs["router-B"].kill()
        mesh.procs["router-B"].wait(15)
        time.sleep(1.0)
        during = tokens(at_c)
        mesh.start("router-B")
        wait(lambda: _listening(mesh.ends["B"]), 60, "router B to listen again")
        listening_s = time.monotonic() - t0
        wait(lambda: EVERYONE <= tokens(at_c), 90, "every service seen from C again")
        resumed_s = time.monotonic() - t0
        for th in threads.values():
            th.join(160)
        second = {ns: th.result for ns, th in threads.items()}
        # a query under way when its router went ends then, without a reply: the demonstration goes on
        wait(lambda: not call(at_c, f"intap/cell1/{keys.service_health('sim')}", timeout=5)["teaching"], 120,
             "cell 1's simulated person to finish the demonstration in flight")
        for sub in subs:
            sub.undeclare()

        # cell 0 (all on A): its demonstration in flight is stored whole, and visible from C
        assert second["intap/cell0"] == in_flight["intap/cell0"], second
        after0 = wait(lambda: graph_with(at_c, "intap/cell0", in_flight["intap/cell0"]), 60,
                      "cell 0's demonstration in flight stored, read from C")
        counters = {f"{ns} {svc}": {k: v for k, v in call(at_c, f"{ns}/{keys.service_health(svc)}", timeout=5)[
            "counters"].items() if k.startswith(("demos", "dropped", "rejected", "skills_without"))}
            for ns in CELLS for svc in ("segmenter", "graph-store")}
        # nothing stored before is lost, on either cell
        after1 = graph(at_c, "intap/cell1")
        assert skill_set(stored["intap/cell0"]) <= skill_set(after0)
        assert skill_set(stored["intap/cell1"]) <= skill_set(after1)
        page_rev_after_restart = call(at_c, "intap/cell0/" + keys.service_health("gui"), timeout=5)["rev"]

        # ---- the mesh works again: the next demonstration of each cell, asked from C, is stored and seen ----
        third = teach_both({ns: at_c for ns in CELLS}, seed=3)
        assert not any(d.startswith("error") for d in third.values()), third
        final = {ns: wait(lambda ns=ns: graph_with(at_c, ns, third[ns]), 60,
                          f"{third[ns]} stored in {ns}, read from C") for ns in CELLS}
        wait(lambda: call(at_c, "intap/cell0/" + keys.service_health("gui"), timeout=5)["rev"]
             == graph(at_c, "intap/cell0")["rev"], 30, "the page on C to show the stored graph again")
        show = mesh.intap("graph", "show", "--namespace", "intap/cell0")
        assert all(d in show.stdout for d in (first["intap/cell0"], in_flight["intap/cell0"], third["intap/cell0"]))

    # what the restart cost: reported, not asserted
    def gaps(ts: list[float]) -> int:
        steps = [round((b - a) / 0.002) for a, b in zip(ts, ts[1:], strict=False)]
        return sum(s - 1 for s in steps if s > 1)

    cell1_fate = ("stored" if in_flight["intap/cell1"] in demos(final["intap/cell1"]) else "not stored")
    report = {
        "router_B_listening_again_s": round(listening_s, 1), "everyone_seen_from_C_again_s": round(resumed_s, 1),
        "tokens_seen_from_C_while_B_down": sorted(during),
        "robot_ft_missed": {k: gaps(v) for k, v in seen.items()}, "robot_ft_received": {k: len(v) for k, v in
                                                                                          seen.items()},
        "cell0_in_flight": in_flight["intap/cell0"], "cell0_reply": second["intap/cell0"],
        "cell1_in_flight": in_flight["intap/cell1"], "cell1_reply": second["intap/cell1"][:120],
        "cell1_in_flight_demo": cell1_fate, "counters": counters,
        "final_warnings": {m["demo_id"]: m.get("warnings", []) for m in finals
                           if m["demo_id"] in in_flight.values()},
        "page_rev_after_restart_vs_store": (page_rev_after_restart, after0["rev"]),
        "load_average": os.getloadavg()[0],
    }
    record_property("mesh_restart", report)
    print(f"\nmesh restart of router B: {json.dumps(report, indent=1)}")
