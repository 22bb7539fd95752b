"""The deployment files: compose.yaml parses, every service command exists, the Zenoh configs load, and every
container logs in as itself with only its own secret (docs/security.md).

Docker itself cannot run on the development machines; this checks everything short of that.
"""

from __future__ import annotations

import json
import shlex

import yaml
import zenoh

from cli.main import build_parser, parse
from cli.system import service_parser
from shared.session import SessionSettings, build_config
from tests.conftest import REPO


def compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_compose_has_a_router_with_health_check_and_every_service():
    c = compose()
    services = c["services"]
    assert "healthcheck" in services["zenohd"]
    assert {"sim", "segmenter", "graph-store", "executor", "viewer", "gui"} <= set(services)
    assert "graph-data" in c["volumes"] and any("graph-data:" in v for v in services["graph-store"]["volumes"])
    for name, svc in services.items():
        if name != "zenohd":
            assert svc["depends_on"]["zenohd"]["condition"] == "service_healthy"


def test_every_service_command_parses_with_the_intap_cli():
    parser = build_parser()
    for name, svc in compose()["services"].items():
        if name == "zenohd":
            continue
        args = parse(parser, svc["command"])
        assert callable(args.func), f"{name}: {shlex.join(svc['command'])}"
        if getattr(args, "service_command", None):  # the service's own flags parse too
            service_parser(args.service_command)[1].parse_args(args.rest)


def test_zenoh_configs_load_and_the_session_config_is_a_client_of_the_router():
    router = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    assert router.get_json("mode") == '"router"'
    s = SessionSettings(config_file=str(REPO / "deploy/zenoh/session.json5")).resolved()
    assert (s.mode, s.connect, s.namespace) == ("client", ["tcp/zenohd:7447"], "intap/cell0")
    build_config(s)


def test_image_installs_the_locked_versions():
    text = (REPO / "Dockerfile").read_text()
    assert "requirements.lock" in text and 'ENTRYPOINT ["intap"]' in text


def test_every_service_logs_in_as_itself_with_only_its_own_password(tmp_path):
    c = compose()
    subjects = json.loads(zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5")).get_json(
        "access_control/subjects"))
    usernames = {u for s in subjects for u in s.get("usernames") or []}
    for name, svc in c["services"].items():
        if name == "zenohd":
            continue
        env = svc["environment"]
        assert env["INTAP_USER"] == name and name in usernames, name
        assert svc["secrets"] == [{"source": name, "target": f"{name}.password"}], name
        assert c["secrets"][name] == {"file": f"./secrets/{name}.password"}
        (tmp_path / f"{name}.password").write_text("pw\n")
        (tmp_path / f"{name}.password").chmod(0o600)
        s = SessionSettings(config_file=str(REPO / "deploy/zenoh/session.json5"), user=env["INTAP_USER"],
                            secrets=str(tmp_path))
        assert build_config(s).get_json("transport/auth/usrpwd/user") == json.dumps(name)


def test_the_router_reads_its_dictionary_and_is_published_on_loopback_only():
    c = compose()
    router = c["services"]["zenohd"]
    conf = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    target = next(s["target"] for s in router["secrets"] if s["source"] == "users")
    assert f"{router['working_dir']}/{dictionary}" == f"/run/secrets/{target}"
    assert conf.get_json("access_control/enabled") == "true"
    assert router["ports"] == ["127.0.0.1:7447:7447"] and "/etc/zenoh/router.json5" in router["command"]
    assert all(p.startswith("127.0.0.1:") for p in c["services"]["viewer"]["ports"]), "the Rerun viewer has no login"
