"""The one place that turns files, environment and flags into a Zenoh session (STYLE.md, zenoh examples).

Precedence, lowest first: Zenoh's defaults, the JSON5 file named by `--config` or `ZENOH_CONFIG`, the
`INTAP_*` environment variables, command-line flags. Multicast scouting is always off and endpoints are
explicit; the cell namespace (`intap/cell0` by default) is Zenoh's own `namespace` option, so every key a
service uses is relative to its cell.

Credentials (docs/security.md) come the same way: `--user NAME` / `INTAP_USER` names the identity and
`--secrets DIR` / `INTAP_SECRETS` the folder `scripts/make-certs.sh` wrote; on tls/ links `DIR/NAME.crt` +
`DIR/NAME.key` + `DIR/ca.crt` are the mutual-TLS certificate, on other links `DIR/NAME.password` the usrpwd
login. A router started by `router_settings()` loads `INTAP_ROUTER_CONFIG` (e.g. deploy/zenoh/router.json5,
with access control).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import stat
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from shared import keys

log = logging.getLogger(__name__)
#: endpoint schemes of links that authenticate by certificate (mutual TLS) rather than password
TLS_SCHEMES = ("tls/", "quic/")
#: link lease in ms: a frozen peer's liveliness token goes after this (ARCHITECTURE.md section 9)
LEASE_MS = 2000


@dataclass
class SessionSettings:
    """How to reach the Zenoh network; each field may come from a flag, an `INTAP_*` variable or the file.

    None means "not given here": `resolved()` fills it from the config file, else from the defaults.
    """

    config_file: str | None = None  # JSON5 Zenoh config (--config, ZENOH_CONFIG)
    mode: str | None = None  # client (through a router, default), peer or router (--mode, INTAP_MODE)
    connect: list[str] | None = None  # endpoints to connect to (--connect, INTAP_CONNECT)
    listen: list[str] | None = None  # endpoints to listen on (--listen, INTAP_LISTEN)
    namespace: str | None = None  # the cell, default intap/cell0 (--namespace, INTAP_NAMESPACE); "" for none
    user: str | None = None  # identity: usrpwd user and certificate common name (--user, INTAP_USER)
    secrets: str | None = None  # folder of NAME.password / NAME.crt / NAME.key / ca.crt (--secrets, INTAP_SECRETS)

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> SessionSettings:
        env = dict(os.environ if env is None else env)
        return cls(
            config_file=env.get("ZENOH_CONFIG") or None,
            mode=env.get("INTAP_MODE") or None,
            connect=_endpoints(env["INTAP_CONNECT"]) if env.get("INTAP_CONNECT") else None,
            listen=_endpoints(env["INTAP_LISTEN"]) if env.get("INTAP_LISTEN") else None,
            namespace=env.get("INTAP_NAMESPACE"),
            user=env.get("INTAP_USER") or None,
            secrets=env.get("INTAP_SECRETS") or None,
        )

    def resolved(self) -> SessionSettings:
        """Every field decided: given here, else from the config file, else the defaults."""
        file: dict[str, object] = {}
        if self.config_file:
            conf = _load(self.config_file)
            file = {name: json.loads(conf.get_json(path)) for name, path in (
                ("mode", "mode"), ("connect", "connect/endpoints"), ("listen", "listen/endpoints"),
                ("namespace", "namespace"))}
        mode = str(self.mode or file.get("mode") or "client")
        connect = self.connect if self.connect is not None else _per_mode(file.get("connect"), mode)
        if not connect and mode != "router" and not self.config_file:
            connect = [keys.DEFAULT_ROUTER]
        listen = self.listen if self.listen is not None else _per_mode(file.get("listen"), mode)
        namespace = self.namespace if self.namespace is not None else (file.get("namespace")
                                                                      or keys.DEFAULT_NAMESPACE)
        return replace(self, mode=str(mode), connect=connect, listen=listen, namespace=str(namespace).strip("/"))


def _per_mode(value: object, mode: str) -> list[str]:
    """Endpoints from a config value: a list, or Zenoh's per-mode map {router: [...], peer: [...], ...}."""
    if isinstance(value, dict):
        value = value.get(mode)
    return [str(e) for e in value] if isinstance(value, list) else []


def _load(path: str) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(path)
    except Exception as e:  # zenoh raises ZError with the parser's text
        raise ValueError(f"cannot load Zenoh config {path}: {e}") from None


def _endpoints(text: str) -> list[str]:
    return [e.strip() for e in text.split(",") if e.strip()]


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The same Zenoh flags on every command that talks to the network."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--config", dest="zenoh_config", metavar="FILE", help="Zenoh JSON5 config (or ZENOH_CONFIG)")
    g.add_argument("--mode", dest="zenoh_mode", choices=("client", "peer", "router"), help="session mode")
    g.add_argument("--connect", dest="zenoh_connect", metavar="ENDPOINT", action="append",
                   help=f"endpoint to connect to, repeatable (default {keys.DEFAULT_ROUTER})")
    g.add_argument("--listen", dest="zenoh_listen", metavar="ENDPOINT", action="append",
                   help="endpoint to listen on, repeatable")
    add_namespace_arg(g)
    g.add_argument("--user", dest="zenoh_user", metavar="NAME",
                   help="identity to log in as (or INTAP_USER); its secrets are in --secrets")
    g.add_argument("--secrets", dest="zenoh_secrets", metavar="DIR",
                   help="folder of NAME.password / NAME.crt+key / ca.crt from scripts/make-certs.sh (or INTAP_SECRETS)")


def add_namespace_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """`--namespace NS`, read by `settings_from_args`: on every networked command, and on `intap up`, which
    has no other Zenoh flag of a client."""
    parser.add_argument("--namespace", dest="zenoh_namespace", metavar="NS",
                        help=f"the cell's key prefix (default {keys.DEFAULT_NAMESPACE}, or INTAP_NAMESPACE)")


def settings_from_args(args: argparse.Namespace | None) -> SessionSettings:
    s = SessionSettings.from_env()
    if args is None:
        return s
    if getattr(args, "zenoh_config", None):
        s.config_file = args.zenoh_config
    if getattr(args, "zenoh_mode", None):
        s.mode = args.zenoh_mode
    if getattr(args, "zenoh_connect", None):
        s.connect = [e for arg in args.zenoh_connect for e in _endpoints(arg)]
    if getattr(args, "zenoh_listen", None):
        s.listen = [e for arg in args.zenoh_listen for e in _endpoints(arg)]
    if getattr(args, "zenoh_namespace", None) is not None:
        s.namespace = args.zenoh_namespace
    if getattr(args, "zenoh_user", None):
        s.user = args.zenoh_user
    if getattr(args, "zenoh_secrets", None):
        s.secrets = args.zenoh_secrets
    return s


def build_config(settings: SessionSettings) -> zenoh.Config:
    """A `zenoh.Config` from settings; raises ValueError with the reason if the file or a value is bad."""
    s = settings.resolved()
    conf = _load(s.config_file) if s.config_file else zenoh.Config()
    _insert(conf, "mode", s.mode)
    _insert(conf, "scouting/multicast/enabled", False)
    _insert(conf, "transport/link/tx/lease", LEASE_MS)
    _insert(conf, "timestamping/enabled", {"router": True, "peer": True, "client": True})
    if s.connect:
        _insert(conf, "connect/endpoints", s.connect)
    if s.listen:
        _insert(conf, "listen/endpoints", s.listen)
    if s.namespace:
        _insert(conf, "namespace", s.namespace)
    elif s.config_file:  # "": no namespace, whatever the file says
        _insert(conf, "namespace", None)
    if s.user or s.secrets:
        _apply_identity(conf, s)
    return conf


def _apply_identity(conf: zenoh.Config, s: SessionSettings) -> None:
    """Log in as `s.user` with what `s.secrets` holds for it: the link decides which.

    TLS links (tls/, quic/) authenticate by the certificate (mutual TLS: its common name is the identity) and carry
    no password: a router without a usrpwd dictionary refuses a login it does not expect. Other links (tcp/ on
    loopback) use the password.
    """
    if not (s.user and s.secrets):
        raise ValueError("credentials need both an identity (--user / INTAP_USER) and its secrets folder "
                         "(--secrets / INTAP_SECRETS)")
    folder = Path(s.secrets)
    if not folder.is_dir():
        raise ValueError(f"secrets folder {folder} does not exist (make it with scripts/make-certs.sh)")
    endpoints = [*(s.connect or []), *(s.listen or [])]
    tls_links = any(e.startswith(TLS_SCHEMES) for e in endpoints)
    plain_links = not endpoints or any(not e.startswith(TLS_SCHEMES) for e in endpoints)
    password, cert, key, ca = (folder / f"{s.user}.password", folder / f"{s.user}.crt", folder / f"{s.user}.key",
                               folder / "ca.crt")
    if plain_links:
        if not password.is_file():
            raise ValueError(f"no password for {s.user} in {folder} (expected {password.name}; make it with "
                             "scripts/make-certs.sh --passwords)")
        _warn_if_readable(password)
        _insert(conf, "transport/auth/usrpwd/user", s.user)
        _insert(conf, "transport/auth/usrpwd/password", password.read_text().strip())
    if tls_links:
        missing = [p.name for p in (cert, key, ca) if not p.is_file()]
        if missing:
            raise ValueError(f"no certificate for {s.user} in {folder}: {', '.join(missing)} missing (make them "
                             "with scripts/make-certs.sh)")
        _warn_if_readable(key)
        tls = {"root_ca_certificate": str(ca), "enable_mtls": True,
               "connect_certificate": str(cert), "connect_private_key": str(key)}
        if s.mode != "client":  # peers and routers also accept links: they present the same certificate
            tls |= {"listen_certificate": str(cert), "listen_private_key": str(key)}
        for name, value in tls.items():
            _insert(conf, f"transport/link/tls/{name}", value)


def _warn_if_readable(path: Path) -> None:
    if path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s is readable by other users; chmod 600 it", path)


def _insert(conf: zenoh.Config, path: str, value: object) -> None:
    try:
        conf.insert_json5(path, json.dumps(value))
    except Exception as e:
        raise ValueError(f"bad Zenoh setting {path}={value!r}: {e}") from None


def open_session(settings: SessionSettings | argparse.Namespace | None = None) -> zenoh.Session:
    """Open a session; fails with ConnectionError in words when no router answers."""
    s = (settings if isinstance(settings, SessionSettings) else settings_from_args(settings)).resolved()
    conf = build_config(s)
    try:
        return zenoh.open(conf)
    except Exception as e:
        where = ", ".join((s.listen if s.mode == "router" else s.connect) or []) or "(no endpoints)"
        hint = ""
        if s.mode == "client":
            reachable = [ep for ep in s.connect or [] if _listening(ep)]
            if reachable:  # a router is there and refused this session: not an outage
                hint = (f" — a router listens at {', '.join(reachable)} but refused this session: " + (
                    f"it does not accept {s.user}'s credentials from {s.secrets}, or needs TLS (docs/security.md)"
                    if s.user else "it needs a login (--user and --secrets) or TLS (docs/security.md)"))
            else:
                hint = " — no router answers there: is it running? start one with `intap up`"
        reason = str(e).split(" at /")[0].strip()
        raise ConnectionError(f"cannot open a Zenoh {s.mode} session at {where}{hint} ({reason})") from None


def _listening(endpoint: str, timeout: float = 1.0) -> bool:
    """Whether something accepts TCP connections at a tcp/ or tls/ endpoint (`tcp/host:port`)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except OSError:
        return False


def router_settings(listen: list[str] | None = None, config_file: str | None = None,
                    connect: list[str] | None = None) -> SessionSettings:
    """Settings of the hub: a Python session in router mode (no zenohd needed) listening on `listen`.

    `config_file` (default: `INTAP_ROUTER_CONFIG`) is a router config such as deploy/zenoh/router.json5, whose
    access control and authentication then apply; `listen` still replaces its endpoints, and so does `connect` when
    given: the other routers this one links to (a mesh of routers, docs/topology.md). Zenoh retries a router's
    links until they answer, and again after one breaks.
    """
    return SessionSettings(config_file=config_file or os.environ.get("INTAP_ROUTER_CONFIG") or None, mode="router",
                           connect=connect or [], listen=listen or [keys.DEFAULT_ROUTER], namespace="")
