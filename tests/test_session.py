"""Session settings: precedence of defaults, config file, environment and flags; bad files fail clearly."""

from __future__ import annotations

import argparse

import pytest

from shared import keys
from shared.session import SessionSettings, add_zenoh_args, build_config, open_session, settings_from_args


def test_defaults_reach_the_local_router():
    s = SessionSettings().resolved()
    assert (s.mode, s.connect, s.namespace) == ("client", [keys.DEFAULT_ROUTER], keys.DEFAULT_NAMESPACE)


def test_file_then_env_then_flags(tmp_path, monkeypatch):
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:7001"]}, namespace: "factory/cell9"}')
    assert SessionSettings(config_file=str(f)).resolved().namespace == "factory/cell9"
    monkeypatch.setenv("ZENOH_CONFIG", str(f))
    monkeypatch.setenv("INTAP_CONNECT", "tcp/127.0.0.1:7002")
    s = SessionSettings.from_env().resolved()
    assert (s.mode, s.connect, s.namespace) == ("peer", ["tcp/127.0.0.1:7002"], "factory/cell9")
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    s = settings_from_args(p.parse_args(["--namespace", "intap/cell3", "--connect", "tcp/127.0.0.1:7003"])).resolved()
    assert (s.connect, s.namespace, s.config_file) == (["tcp/127.0.0.1:7003"], "intap/cell3", str(f))
    conf = build_config(s)
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("namespace") == '"intap/cell3"'


def test_bad_config_file_is_a_clear_error(tmp_path):
    f = tmp_path / "bad.json5"
    f.write_text("{mode: ")
    with pytest.raises(ValueError, match="cannot load Zenoh config"):
        build_config(SessionSettings(config_file=str(f)))
    with pytest.raises(ValueError, match="cannot load Zenoh config"):
        build_config(SessionSettings(config_file=str(tmp_path / "absent.json5")))


def test_no_router_is_a_clear_connection_error():
    with pytest.raises(ConnectionError, match="is the router running"):
        open_session(SessionSettings(connect=["tcp/127.0.0.1:9"]))
