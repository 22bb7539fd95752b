"""The service base over a real Zenoh router: health, liveliness, validation counters, errors, shutdown."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from shared import keys, schema
from shared.service import QueryError, RemoteError, Service, alive_services, call
from shared.session import open_session
from tests.conftest import serving, wait_for


class Echo(Service):
    name = "echo"

    def setup(self) -> None:
        self.got: list[dict[str, Any]] = []
        self.subscribe(keys.ROBOT_FT, self.got.append, time_checked=True)
        self.queryable("test/double", self.double, args=schema.Schema({}, {"x": schema.any_value}))

    def double(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        if not isinstance(args.get("x"), int):
            raise QueryError("bad_argument", "x must be an integer")
        return {"y": 2 * args["x"]}


@pytest.fixture
def echo(zsettings):
    with serving(Echo(zsettings)) as (svc,):
        yield svc


def test_valid_samples_delivered_bad_ones_counted(echo, zsettings):
    with open_session(zsettings) as s:
        time.sleep(0.2)
        s.put(keys.ROBOT_FT, schema.encode(keys.ROBOT_FT, {"t": 1.0, "f": [0, 0, 1], "tau": [0, 0, 0]}))
        s.put(keys.ROBOT_FT, b"\xc1 not msgpack")
        s.put(keys.ROBOT_FT, schema.pack({"t": 2.0, "f": [0, 0, float("nan")], "tau": [0, 0, 0]}))
        s.put(keys.ROBOT_FT, schema.pack({"t": 3.0, "f": [0, 0], "tau": [0, 0, 0]}))
        s.put(keys.ROBOT_FT, schema.encode(keys.ROBOT_FT, {"t": 0.5, "f": [0, 0, 1], "tau": [0, 0, 0]}))
        s.put(keys.ROBOT_FT, schema.encode(keys.ROBOT_FT, {"t": 1.002, "f": [0, 0, 2], "tau": [0, 0, 0]}))
        wait_for(lambda: len(echo.got) == 2, 3)
        assert [m["t"] for m in echo.got] == [1.0, 1.002]
        health = call(s, keys.service_health("echo"))
        assert health["counters"]["rejected.robot/ft"] == 3
        assert health["counters"]["rejected.robot/ft.time_behind"] == 1  # out of order (shared.clock)
        assert health["counters"]["received.robot/ft"] == 2
        assert "echo" in alive_services(s)


def test_query_reply_and_error_reply(echo, zsettings):
    with open_session(zsettings) as s:
        assert call(s, "test/double", {"x": 21}) == {"y": 42}
        with pytest.raises(RemoteError) as e:
            call(s, "test/double", {"x": "21"})
        assert e.value.code == "bad_argument"
        with pytest.raises(RemoteError) as e:
            call(s, "test/nobody", {}, timeout=0.5)
        assert e.value.code == "no_reply"
        # nothing serves the key: the query ends at once, and the message says so rather than "within 600 s"
        start = time.monotonic()
        with pytest.raises(RemoteError) as e:
            call(s, "test/nobody", {}, timeout=600)
        assert time.monotonic() - start < 60 and e.value.code == "no_reply"
        assert e.value.message.startswith("nothing answers test/nobody (the query ended after 0."), e.value.message
        assert "600" not in e.value.message


def test_liveliness_token_goes_with_the_service(zsettings):
    svc = Echo(zsettings)
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False})
    th.start()
    assert svc.wait_ready()
    with open_session(zsettings) as s:
        assert "echo" in alive_services(s)
        svc.stop()
        th.join(5)
        wait_for(lambda: "echo" not in alive_services(s, 0.3), 3)


@pytest.mark.slow
def test_namespaces_isolate_cells(echo, zsettings):
    other = type(zsettings)(mode="client", connect=zsettings.connect, namespace="intap/other")
    with open_session(other) as s:
        time.sleep(0.2)
        s.put(keys.ROBOT_FT, schema.encode(keys.ROBOT_FT, {"t": 9.0, "f": [0, 0, 1], "tau": [0, 0, 0]}))
        time.sleep(0.3)
        assert echo.got == []
        assert "echo" not in alive_services(s, 0.3)


class Undeclared(Service):
    name = "undeclared"

    def setup(self) -> None:
        self.queryable("test/unknown", lambda args, key: {})


def test_a_queryable_without_an_argument_schema_does_not_start(zsettings):
    """Every queryable's arguments are checked: one that has none in schema.QUERY_ARGS (and gives none) fails."""
    svc = Undeclared(zsettings)
    with pytest.raises(schema.SchemaError, match="no argument schema for the queryable 'test/unknown'"):
        svc.run(install_signals=False)
