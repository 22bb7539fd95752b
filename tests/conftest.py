"""Shared fixtures: a real Zenoh router on a free loopback port, and session settings that reach it."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared.session import SessionSettings, open_session, router_settings

REPO = Path(__file__).resolve().parents[1]
#: the team's handbook folder beside the project (absent in some checkouts: tests using it skip)
HANDBOOK = REPO.parent / "shared"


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
