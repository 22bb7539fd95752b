"""Shared fixtures: a real Zenoh router on a free loopback port, and session settings that reach it."""

from __future__ import annotations

import contextlib
import inspect
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from shared.session import SessionSettings, open_session, router_settings

REPO = Path(__file__).resolve().parents[1]
#: the team's handbook folder beside the project (absent in some checkouts: tests using it skip)
HANDBOOK = REPO.parent / "shared"


T = TypeVar("T")


def wait_for(cond: Callable[[], T], timeout: float, what: str | Callable[[], str] | None = None, *,
             every: float = 0.02, ignore: tuple[type[BaseException], ...] = ()) -> T:
    """Call `cond` every `every` s until it returns something truthy, and return that; after `timeout` s fail
    with what was awaited (`what`, or a callable giving it, or else where `cond` is written) and the last value
    `cond` returned. Exceptions of the `ignore` types count as "not yet" (e.g. a query to a service restarting)."""
    end = time.monotonic() + timeout
    last: Any = None
    while True:
        try:
            last = cond()
        except ignore as exc:
            last = exc
        else:
            if last:
                return last
        if time.monotonic() >= end:
            break
        time.sleep(every)
    if what is None:
        what = _written(cond)
    elif callable(what):
        what = what()
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; the last value seen: {last!r:.300}")


def _written(cond: Callable[[], Any]) -> str:
    """How `cond` is written, for a failure message: a lambda's body and where it is, else its name."""
    code = getattr(cond, "__code__", None)
    if code is None:
        return repr(cond)
    where = f"{Path(code.co_filename).name}:{code.co_firstlineno}"
    try:
        text = inspect.getsource(cond)
    except (OSError, TypeError):
        return f"{cond.__name__} at {where}"
    if cond.__name__ != "<lambda>" or "lambda" not in text:
        return f"{cond.__name__} at {where}"
    body, depth = text[text.index("lambda"):].partition(":")[2], 0
    for i, ch in enumerate(body):  # the lambda ends at the first comma or closing bracket of its own level
        depth += (ch in "([{") - (ch in ")]}")
        if depth < 0 or (depth == 0 and ch == ","):
            body = body[:i]
            break
    return f"{' '.join(body.split())} ({where})"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router() -> Iterator[str]:
    """A Python session in router mode, the hub of the test; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(router_settings([endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def zsettings(router: str) -> SessionSettings:
    """Client settings for the test router, in a namespace of the test's own."""
    return SessionSettings(mode="client", connect=[router], namespace="intap/test")


@pytest.fixture
def client(zsettings: SessionSettings) -> Iterator[Any]:
    """A client session on the test router (after a moment for its routes to settle)."""
    with open_session(zsettings) as s:
        time.sleep(0.2)
        yield s


@contextlib.contextmanager
def serving(*services: Any) -> Iterator[tuple[Any, ...]]:
    """Run services in threads of this process (each with its own Zenoh session); stop and join them after."""
    started: list[tuple[Any, threading.Thread]] = []
    try:
        for svc in services:
            th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
            th.start()
            started.append((svc, th))
            assert svc.wait_ready(20), f"{svc.name} did not start"
        yield services
    finally:
        for svc, _ in started:
            svc.stop()
        for svc, th in started:
            th.join(15)
            assert not th.is_alive(), f"{svc.name} did not stop"


def stop_processes(procs: Iterable[subprocess.Popen[Any]], timeout: float = 15.0) -> None:
    """SIGTERM every running one (SIGCONT first, for one a test stopped), wait `timeout` s each, then kill:
    a test leaves no process behind."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
