"""`intap demo`: the main job, end to end in simulation (issue 6, thesis chapters 3-4).

Starts a Zenoh router and every service as its own process (as `intap up` would, on a private port and
namespace), lets the simulated person demonstrate the stamping task with a forceful set-down while the
task graph forms live, answers the store's question about the surplus Press of the set-down ("merge": the
thesis's relabel + RELOAD of section 4.4 as one edit; active learning, issue 8), executes the graph and
prints a summary. The output folder keeps the demonstration and execution recordings (MCAP), the viewer's
`.rrd` and the graph store.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cli.system import SERVICE_CMD
from services.graph_store import ask
from shared import keys
from shared.cli import CliError
from shared.service import RemoteError, alive_services, call, hold_operator_token, subscribe_valid
from shared.session import SessionSettings, open_session, router_settings
from shared.skills import DISPLAY_NAMES, skill_number, skill_ref

NAMESPACE = "intap/demo"
MARK = {"predicting": "?", "preliminary": "", "final": ""}


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job, end to end in simulation")
    p.add_argument("--out", type=Path, default=Path("intap-demo"), help="folder for the results (default %(default)s)")
    p.add_argument("--seed", type=int, default=7, help="seed of the simulated demonstration (default %(default)s)")
    p.add_argument("--speed", type=float, default=2.0, help="simulation speed, x real time (default %(default)s)")
    p.add_argument("--viewer", choices=("auto", "native", "web", "none"), default="none",
                   help="also show the Rerun viewer (the .rrd file is always saved; default %(default)s)")
    p.add_argument("--gui", action="store_true", help="also serve the tablet page on http://127.0.0.1:8080")
    p.add_argument("--port", type=int, default=7450, help="loopback port of the demo's router (default %(default)s)")
    p.set_defaults(func=run_demo)


class Demo:
    """The running system of one demo: router, service processes, a client session."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out: Path = args.out
        self.endpoint = f"tcp/127.0.0.1:{args.port}"
        self.env = {**os.environ, "INTAP_CONNECT": self.endpoint, "INTAP_MODE": "client",
                    "INTAP_NAMESPACE": NAMESPACE}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.started: dict[str, float] = {}  # name -> monotonic time its process was started
        self.logs: list[Any] = []
        self.t_start = time.monotonic()

    def say(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t_start:5.1f} s] {text}", flush=True)

    def start(self, name: str, *extra: str, background: bool = False) -> None:
        """Start `intap EXTRA...` as a process; `background` ones (viewer, recorders) yield the CPU first,
        so that on a small machine the robot's loop (sim, executor) keeps its time."""
        log = (self.out / "logs" / f"{name}.log").open("wb")
        self.logs.append(log)
        self.started[name] = time.monotonic()
        self.procs[name] = subprocess.Popen([*SERVICE_CMD, *extra], env=self.env, stdout=log,
                                            stderr=subprocess.STDOUT,
                                            preexec_fn=(lambda: os.nice(10)) if background else None)

    def wait_recording(self, name: str, timeout: float = 60.0) -> None:
        """Until the recorder `name` listens (`intap record` prints "intap: recording" once subscribed): a
        niced recorder on a loaded machine takes seconds to start, and what it misses is not in the file."""
        path = self.out / "logs" / f"{name}.log"
        end = time.monotonic() + timeout
        while b"intap: recording" not in path.read_bytes():
            if self.procs[name].poll() is not None:
                raise CliError(f"demo: the recorder {name} exited (code {self.procs[name].returncode}); see {path}")
            if time.monotonic() > end:
                raise CliError(f"demo: the recorder {name} did not start within {timeout:g} s; see {path}")
            time.sleep(0.1)
        # its subscriptions reach the router, and the caller's own (a second at least since the start)
        time.sleep(max(0.2, 1.0 - (time.monotonic() - self.started[name])))

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in self.procs.items():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                self.say(f"{name} did not stop within 15 s; killed")
                p.kill()
                p.wait()
        for log in self.logs:
            log.close()

    def wait_alive(self, session: Any, names: list[str], timeout: float = 180.0) -> None:
        end = time.monotonic() + timeout
        while True:
            alive = set(alive_services(session, 0.5))
            if set(names) <= alive:
                return
            for name, p in self.procs.items():
                if p.poll() is not None:
                    raise CliError(f"demo: the {name} service exited (code {p.returncode}); "
                                   f"see {self.out / 'logs' / (name + '.log')}")
            if time.monotonic() > end:
                raise CliError(f"demo: services not up after {timeout:.0f} s: {', '.join(set(names) - alive)}")


def _line(skills: list[dict[str, Any]]) -> str:
    return " > ".join(DISPLAY_NAMES.get(s["label"], s["label"]) + MARK.get(s["status"], "") for s in skills)


def run_demo(args: argparse.Namespace) -> int:
    if not args.speed > 0:
        raise CliError(f"demo: --speed must be positive, got {args.speed:g}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "logs").mkdir(exist_ok=True)
    for stale in ("graph.db", "graph.db-wal", "graph.db-shm", "demo.rrd"):
        (args.out / stale).unlink(missing_ok=True)
    demo = Demo(args)
    summary: dict[str, Any] = {"seed": args.seed}
    try:
        with open_session(router_settings([demo.endpoint])):
            demo.say(f"router on {demo.endpoint}, namespace {NAMESPACE}; starting the services")
            demo.start("sim", "sim", "--speed", str(args.speed))
            demo.start("segmenter", "segmenter")
            demo.start("graph-store", "graph-store", "--db", str(args.out / "graph.db"))
            demo.start("executor", "executor")
            demo.start("viewer", "viewer", "--viewer", args.viewer, "--save", str(args.out / "demo.rrd"),
                       background=True)
            services = ["sim", "segmenter", "graph-store", "executor", "viewer"]
            if args.gui:
                demo.start("gui", "gui")
                services.append("gui")
            client = SessionSettings(mode="client", connect=[demo.endpoint], namespace=NAMESPACE)
            with open_session(client) as s:
                demo.wait_alive(s, services)
                demo.say("all services up: " + ", ".join(services))
                summary.update(_teach(demo, s, args))
                summary.update(_correct(demo, s, summary["demo_id"]))
                summary.update(_execute(demo, s))
    finally:
        demo.stop_all()
    summary["files"] = sorted(str(p) for p in args.out.iterdir() if p.is_file())
    _print_summary(summary, args.out)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0 if summary.get("execution") == "done" else 1


def _teach(demo: Demo, s: Any, args: argparse.Namespace) -> dict[str, Any]:
    demo.start("record-demo", "record", "--out", str(args.out / "demonstration.mcap"), "--connect", demo.endpoint,
               "--namespace", NAMESPACE, background=True)
    demo.wait_recording("record-demo")
    shown: list[str] = []

    def on_preliminary(msg: dict[str, Any]) -> None:
        line = _line(msg["skills"])
        if not shown or line != shown[-1]:
            shown.append(line)
            demo.say(f"live graph: {line}")

    sub = subscribe_valid(s, keys.GRAPH_PRELIMINARY, on_preliminary)
    demo.say("the simulated person demonstrates the stamping task (with a forceful set-down)...")
    try:
        reply = call(s, keys.SIM_TEACHER, {"scenario": "stamping", "seed": args.seed, "forceful_setdown": 1.0},
                     timeout=300)
    except RemoteError as e:
        raise CliError(f"demo: the demonstration failed: {e.message}") from None
    finally:
        sub.undeclare()
    demo.say(f"demonstration {reply['demo_id']} done ({reply['duration_s']:.1f} s of robot time)")
    truth = [t["label"] for t in reply.get("truth", [])]
    graph = _wait_graph(s, lambda g: len(g["skills"]) > 0, 30.0)
    demo.say(f"stored task graph (rev {graph['rev']}): {_line(graph['skills'])}")
    try:
        demo.procs["record-demo"].wait(30)
    except subprocess.TimeoutExpired:
        demo.say("the demonstration recorder did not see the end of teaching within 30 s; stopping it")
        demo.procs["record-demo"].send_signal(signal.SIGINT)
        demo.procs["record-demo"].wait(15)
    return {"demo_id": reply["demo_id"], "truth": truth, "taught": [x["label"] for x in graph["skills"]]}


def _wait_graph(s: Any, ok: Any, timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    while True:
        graph = call(s, keys.GRAPH_CURRENT)
        if ok(graph) or time.monotonic() > end:
            return graph
        time.sleep(0.2)


def _correct(demo: Demo, s: Any, demo_id: str) -> dict[str, Any]:
    """Answer the store's questions as the person would: the forceful set-down's surplus Press was not meant
    (merge it, thesis sections 3.2 and 4.4); label questions are shown and left open (they never block)."""
    corrections = []
    questions = ask.open_questions(s)
    for q in questions:
        demo.say(f"question ({q['kind']}, skill {skill_number(q['skill_index'])}): {q['text']} "
                 f"[{' / '.join(q['options'])}]")
    for reply in ask.answer_open(s, "merge", "merge", demo_id):
        q = reply["question"]
        corrections.append(f"answered 'merge' to: {q['text']} (rev {reply['rev']})")
        demo.say(corrections[-1])
    graph = call(s, keys.GRAPH_CURRENT)
    if corrections:
        demo.say(f"task graph after the answers: {_line(graph['skills'])}")
    else:
        demo.say("no surplus Press to merge")
    left = [q["text"] for q in ask.open_questions(s)]
    return {"questions": [q["text"] for q in questions], "corrections": corrections, "open_questions": left,
            "graph": [x["label"] for x in graph["skills"]]}


def _execute(demo: Demo, s: Any) -> dict[str, Any]:
    """Execute the task graph, the demo itself its operator (it holds the run's operator token)."""
    with hold_operator_token(s, "intap-demo") as operator:
        return _execute_as(demo, s, operator)


def _execute_as(demo: Demo, s: Any, operator: str) -> dict[str, Any]:
    statuses: list[dict[str, Any]] = []

    demo.start("record-exec", "record", "--out", str(demo.out / "execution.mcap"), "--connect", demo.endpoint,
               "--namespace", NAMESPACE, background=True)
    sub = subscribe_valid(s, keys.EXECUTOR_STATUS, statuses.append)
    demo.wait_recording("record-exec")
    try:
        call(s, keys.EXECUTOR_RUN, {"from_index": 0, "operator": operator}, timeout=10)
    except RemoteError as e:
        sub.undeclare()
        demo.say(f"execution refused: {e.message}")
        return {"execution": "refused", "execution_message": e.message}
    demo.say("executing the task graph...")
    seen = 0
    last = ""
    warnings: list[str] = []
    end = time.monotonic() + 300
    state = "running"
    while time.monotonic() < end:
        for st in statuses[seen:]:
            line = f"{st['state']} {st.get('skill_index', '')} {st.get('label', '')}"
            if line != last:
                last = line
                demo.say(f"executor: {st['state']}" + (f", {skill_ref(st['skill_index'], st.get('label', ''))}"
                                                       if st.get("skill_index", -1) >= 0 else "")
                         + (f" — {st['message']}" if st.get("message") else ""))
            for w in st.get("warnings", []):
                if w not in warnings:
                    warnings.append(w)
                    demo.say(f"executor warning: {w}")
            state = st["state"]
        seen = len(statuses)
        if state in ("done", "error"):
            break
        time.sleep(0.1)
    sub.undeclare()
    proc = demo.procs["record-exec"]
    proc.send_signal(signal.SIGINT)
    proc.wait(20)
    message = next((st.get("message", "") for st in reversed(statuses) if st["state"] == state), "")
    return {"execution": state, "execution_message": message, "execution_warnings": warnings}


def _print_summary(summary: dict[str, Any], out: Path) -> None:
    names = [DISPLAY_NAMES.get(x, x) for x in summary.get("taught", [])]
    print("\n=== InTAP demo summary ===")
    print(f"skills taught ({len(names)}): {' > '.join(names) or '-'}")
    if summary.get("truth"):
        print(f"what the person did:      {' > '.join(DISPLAY_NAMES.get(x, x) for x in summary['truth'])}")
    for q in summary.get("open_questions", []):
        print(f"question left open:       {q}")
    for c in summary.get("corrections", []) or ["corrections: none"]:
        print(f"correction: {c}")
    if summary.get("graph"):
        print(f"task graph executed:      {' > '.join(DISPLAY_NAMES.get(x, x) for x in summary['graph'])}")
    print(f"execution: {summary.get('execution', 'not run')}"
          + (f" ({summary['execution_message']})" if summary.get("execution_message") else ""))
    print(f"files in {out}: " + ", ".join(Path(f).name for f in summary.get("files", [])))
    print(f"open the viewer recording with: {rerun_command()} {out / 'demo.rrd'}")


def rerun_command() -> str:
    """How to start the Rerun viewer from here: `rerun` where it is on PATH, else the one beside this Python
    (the project's .venv/bin/rerun, which `./intap` uses without putting it on PATH)."""
    if shutil.which("rerun"):
        return "rerun"
    beside = Path(sys.executable).with_name("rerun")
    try:
        return os.path.relpath(beside)
    except ValueError:  # another drive (Windows)
        return str(beside)


