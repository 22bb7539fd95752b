"""`intap run [--from N]`: execute the stored task graph, printing the progress per skill.

The command is the run's operator: it holds the liveliness token `operator/<id>` on its session while it
follows the run, so if it dies (killed, its link lost) the robot holds (the executor's dead-man). Ctrl-C or
SIGTERM stops the run. What the run does differently from what was taught (a push limited, a skill slowed)
is printed as a warning. A User Interaction's hand-over prints `waiting` and what to do (the teach pedal,
or CONTINUE on the page).
"""

from __future__ import annotations

import argparse
import queue
import threading
import time
from typing import Any

from shared import keys, schema
from shared.cli import CliError
from shared.service import RemoteError, call, hold_operator_token, stop_signals
from shared.session import add_zenoh_args, open_session
from shared.skills import skill_index, skill_number, skill_ref


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="execute the stored task graph (from skill N)")
    p.add_argument("--from", dest="from_number", type=int, default=1, metavar="N",
                   help="start at skill N, numbered from 1 as `intap graph show` prints them (default 1); "
                        "the robot must not need to hold an object there")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the end (default 600)")
    add_zenoh_args(p)
    p.set_defaults(func=_run)


def _describe(msg: dict[str, Any]) -> str:
    where = skill_ref(msg["skill_index"], msg.get("label", "")) if msg.get("skill_index", -1) >= 0 else ""
    text = f"{msg['state']:<8} {where}"
    return f"{text}: {msg['message']}" if msg.get("message") else text


def _run(args: argparse.Namespace) -> int:
    if args.from_number < 1:
        raise CliError(f"run: skills are numbered from 1 (as `intap graph show` prints them); --from "
                       f"{args.from_number} names none")
    got: queue.Queue[dict[str, Any]] = queue.Queue()

    def on_status(sample: Any) -> None:
        try:
            got.put(schema.decode(keys.EXECUTOR_STATUS, sample.payload.to_bytes()))
        except schema.SchemaError:
            pass

    stop = threading.Event()  # Ctrl-C or SIGTERM: the run stops, then the token goes
    with stop_signals(stop), open_session(args) as s, hold_operator_token(s, "intap-run") as operator:
        sub = s.declare_subscriber(keys.EXECUTOR_STATUS, on_status)
        try:
            try:
                reply = call(s, keys.EXECUTOR_RUN, {"from_index": skill_index(args.from_number),
                                                       "operator": operator},
                             timeout=15.0)
            except RemoteError as e:
                raise CliError(f"run: {e.message}", code=1) from None
            print(f"intap: executing {reply['skills']} skills from skill {skill_number(reply['from_index'])} "
                  f"(graph rev {reply['rev']})", flush=True)
            code = _follow(s, got, args.timeout, stop)
            if stop.is_set():
                call(s, keys.EXECUTOR_STOP, timeout=2.0)
                print("intap: stopped", flush=True)
                return 130
            return code
        finally:
            sub.undeclare()


def _follow(session: Any, got: queue.Queue[dict[str, Any]], timeout: float, stop: threading.Event) -> int:
    """Print the run's status until it ends (0 done, 1 error or stopped by someone else) or `stop` is set."""
    end = time.monotonic() + timeout
    last = None
    started = False
    warned: set[str] = set()
    while time.monotonic() < end:
        if stop.is_set():
            return 130
        try:
            msg = got.get(timeout=0.2)
        except queue.Empty:
            continue
        started |= msg["state"] in ("learning", "running", "waiting")  # waiting: its message says what to do
        line = _describe(msg)
        if line != last:
            print(f"  {line}", flush=True)
            last = line
        for w in msg.get("warnings", []):
            if w not in warned:
                warned.add(w)
                print(f"  warning: {w}", flush=True)
        if not started:
            continue
        if msg["state"] == "done":
            return 0
        if msg["state"] == "error":
            return 1
        if msg["state"] == "idle":
            return 1  # stopped by someone else
    call(session, keys.EXECUTOR_STOP, timeout=2.0)
    raise CliError(f"run: not done within {timeout:g} s; the execution was stopped", code=1)
