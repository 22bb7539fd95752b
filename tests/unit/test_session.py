"""Session settings: precedence of defaults, config file, environment and flags; bad files fail clearly."""

from __future__ import annotations

import argparse

import pytest

from shared import keys
from shared.session import (
    SessionSettings,
    add_zenoh_args,
    build_config,
    open_session,
    router_settings,
    settings_from_args,
)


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
    with pytest.raises(ConnectionError, match="no router answers there: is it running"):
        open_session(SessionSettings(connect=["tcp/127.0.0.1:9"]))


def _secrets(folder, name: str, *files: str):
    folder.mkdir(exist_ok=True)
    for f in files:
        (folder / f"{name}{f}" if f.startswith(".") else folder / f).write_text("secret\n")
        (folder / f"{name}{f}" if f.startswith(".") else folder / f).chmod(0o600)
    return folder


def test_credentials_follow_the_link_password_on_tcp_certificate_on_tls(tmp_path, monkeypatch):
    folder = _secrets(tmp_path / "s", "executor", ".password", ".crt", ".key", "ca.crt")
    monkeypatch.setenv("INTAP_USER", "executor")
    monkeypatch.setenv("INTAP_SECRETS", str(folder))
    tcp = build_config(SessionSettings.from_env())
    assert tcp.get_json("transport/auth/usrpwd/user") == '"executor"'
    assert tcp.get_json("transport/auth/usrpwd/password") == '"secret"'
    assert tcp.get_json("transport/link/tls/connect_certificate") == "null"
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    s = settings_from_args(p.parse_args(["--connect", "tls/127.0.0.1:7447", "--user", "executor"]))
    tls = build_config(s)
    assert tls.get_json("transport/auth/usrpwd/user") == "null", "no password on a TLS link"
    assert tls.get_json("transport/link/tls/connect_certificate") == f'"{folder}/executor.crt"'
    assert tls.get_json("transport/link/tls/enable_mtls") == "true"


def test_missing_or_partial_credentials_are_clear_errors(tmp_path):
    folder = _secrets(tmp_path / "s", "viewer", ".crt")
    cases = [(SessionSettings(user="viewer"), "secrets folder"),
             (SessionSettings(user="viewer", secrets=str(tmp_path / "absent")), "does not exist"),
             (SessionSettings(user="viewer", secrets=str(folder)), "no password for viewer"),
             (SessionSettings(user="viewer", secrets=str(folder), connect=["tls/127.0.0.1:7447"]),
              "viewer.key, ca.crt missing")]
    for settings, why in cases:
        with pytest.raises(ValueError, match=why):
            build_config(settings)


def test_the_router_loads_intap_router_config(tmp_path, monkeypatch):
    f = tmp_path / "r.json5"
    f.write_text('{mode: "router", access_control: {enabled: true, default_permission: "deny"}}')
    monkeypatch.setenv("INTAP_ROUTER_CONFIG", str(f))
    conf = build_config(router_settings(["tcp/127.0.0.1:7999"]))
    assert conf.get_json("access_control/enabled") == "true"
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7999"]'
