"""System-level commands: run one service, `intap up` (router + all services), `status`, `teach`.

`SERVICES` names each service's class by module, the one place that imports a service lazily (when it is
run: `intap --help` and every other command do not pay for MuJoCo or Rerun); a name that does not import is
an error, not a service left out.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from shared import keys, schema
from shared.cli import CliError, Parser
from shared.losses import describe_losses, loss_counts
from shared.service import (
    RemoteError,
    Service,
    alive_services,
    call,
    serve_together,
    stop_signals,
    subscribe_valid,
)
from shared.session import (
    SessionSettings,
    add_namespace_arg,
    add_zenoh_args,
    open_session,
    router_settings,
    settings_from_args,
)

log = logging.getLogger("intap")

#: command name -> "module:Class" of every service
SERVICES: dict[str, str] = {
    "sim": "services.sensor_sim.service:SimService",
    "segmenter": "services.segmenter.service:SegmenterService",
    "graph-store": "services.graph_store.service:GraphStoreService",
    "executor": "services.executor.service:ExecutorService",
    "viewer": "services.viewer.service:ViewerService",
    "gui": "services.gui.service:GuiService",
    "tool-estimator": "services.tool_estimator.service:ToolEstimatorService",
    "ros-bridge": "services.ros_bridge.service:RosBridgeService",
}
#: services `intap up` starts only when asked (`--with`, `--only`): the ROS 2 bridge stands for a real robot,
#: which the sim stands for by default (`intap up --without sim --with ros-bridge`)
UP_ON_REQUEST: tuple[str, ...] = ("ros-bridge",)


#: the services whose losses `intap teach` reports (what they rejected, cut or bridged during the demonstration)
LOSS_REPORTERS = ("segmenter", "graph-store", "viewer", "tool-estimator")
#: how long `intap teach` waits for the demonstration's graph/final, and then for the store to append it (s)
FINAL_WAIT_S = 60.0
STORED_WAIT_S = 20.0
#: how long a service's health may take to answer (a viewer catching up with its backlog answers late)
HEALTH_WAIT_S = 10.0

#: `intap up`'s port flags -> (the service, its own flag, that flag's default, what the port is for): two cells
#: on one machine need a page and a viewer port each. A flag is passed on only when given, so the defaults
#: stay the services' own.
UP_PORTS: dict[str, tuple[str, str, int, str]] = {
    "--gui-port": ("gui", "--port", 8080, "port of the tablet page"),
    "--web-port": ("viewer", "--web-port", 9090, "HTTP port of the Rerun web viewer"),
    "--grpc-port": ("viewer", "--grpc-port", 9876, "port of the viewer's gRPC proxy, which the recording streams to"),
}

#: how `intap up` starts a service: this interpreter running the `intap` entry point
SERVICE_CMD = (sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())")


def service_class(command: str) -> type[Service]:
    """The class of the service `command`, its module imported now."""
    module, cls = SERVICES[command].split(":")
    return getattr(importlib.import_module(module), cls)


def add_commands(sub: argparse._SubParsersAction) -> None:
    for command in SERVICES:
        # its flags are parsed by `_run_service`, after importing only this service
        p = sub.add_parser(command, help=f"run the {command} service until Ctrl-C (--help: its flags)",
                           add_help=False)
        p.set_defaults(func=_run_service, service_command=command, takes_rest=True)

    p = sub.add_parser("up", help="one local Zenoh router and all services, until Ctrl-C")
    p.add_argument("--listen", default=keys.DEFAULT_ROUTER, help="router endpoint (default %(default)s)")
    add_namespace_arg(p)
    for flag, (service, service_flag, default, what) in UP_PORTS.items():
        p.add_argument(flag, type=int, metavar="PORT",
                       help=f"{what} (`intap {service} {service_flag}`, default {default})")
    p.add_argument("--only", nargs="+", choices=list(SERVICES), help="start only these services")
    p.add_argument("--without", nargs="+", choices=list(SERVICES), default=[], help="do not start these")
    p.add_argument("--with", dest="also", nargs="+", choices=list(UP_ON_REQUEST), default=[],
                   help="also start these (not started by default)")
    p.set_defaults(func=_up)

    p = sub.add_parser("router", help="only the Zenoh router (a Python session in router mode)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint, repeatable (default: the --config file's, else {keys.DEFAULT_ROUTER})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to link to (a mesh of routers: docs/topology.md), repeatable; replaces "
                        "the --config file's; retried until it answers and after a link breaks")
    p.add_argument("--config", dest="router_config", metavar="FILE",
                   help="router config (JSON5, default INTAP_ROUTER_CONFIG), e.g. deploy/zenoh/mesh/router-b.json5")
    p.set_defaults(func=_router)

    p = sub.add_parser("status", help="which services are alive, and their health")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    add_zenoh_args(p)
    p.set_defaults(func=_status)

    p = sub.add_parser("echo", help="print the messages on a key (wildcards allowed) as JSON lines, until Ctrl-C")
    p.add_argument("key", help="key expression relative to the cell, e.g. robot/ft or graph/*")
    p.add_argument("--count", type=int, default=0, help="stop after this many messages (default: never)")
    add_zenoh_args(p)
    p.set_defaults(func=_echo)

    p = sub.add_parser("query", help="query a key and print each reply as JSON (read-only keys also take wildcards)")
    p.add_argument("key", help="key relative to the cell, e.g. graph/current or service/*/health")
    p.add_argument("--args", default=None, metavar="JSON", help="the query's arguments as a JSON object")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for replies (default 5)")
    add_zenoh_args(p)
    p.set_defaults(func=_query)

    p = sub.add_parser("teach", help="the teach pedal, or (simulation) let the simulated person demonstrate")
    p.add_argument("action", nargs="?", choices=("start", "stop"), help="press the teach pedal to start/stop")
    p.add_argument("--scenario", help="(simulation) the simulated person demonstrates this scenario")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated demonstration")
    p.add_argument("--knob", action="append", default=[], metavar="NAME=VALUE",
                   help="teacher knob for --scenario, repeatable (see `intap dataset generate --help`)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the demonstration")
    add_zenoh_args(p)
    p.set_defaults(func=_teach)


def service_parser(command: str) -> tuple[type[Service], argparse.ArgumentParser]:
    """The service class of `command` and the parser of its flags."""
    cls = service_class(command)
    p = Parser(prog=f"intap {command}", description=(cls.__doc__ or f"the {command} service").strip())
    add_zenoh_args(p)
    if hasattr(cls, "add_arguments"):
        cls.add_arguments(p)
    return cls, p


def _run_service(args: argparse.Namespace) -> int:
    cls, parser = service_parser(args.service_command)
    sargs = parser.parse_args(args.rest)
    services = cls.instances_from_args(sargs)
    if len(services) == 1:
        services[0].run()
    else:
        serve_together(services)
    return 0


def _router(args: argparse.Namespace) -> int:
    config = args.router_config or os.environ.get("INTAP_ROUTER_CONFIG") or None
    file = SessionSettings(config_file=config, mode="router").resolved() if config else None
    listen = args.listen or (file.listen if file else None) or [keys.DEFAULT_ROUTER]
    connect = args.connect or (file.connect if file else [])
    stop = threading.Event()
    with stop_signals(stop), open_session(router_settings(listen, config, connect)):
        linked = f", linked to {', '.join(connect)}" if connect else ""
        print(f"intap: Zenoh router listening on {', '.join(listen)}{linked} (Ctrl-C to stop)", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def _up(args: argparse.Namespace) -> int:
    default = [n for n in SERVICES if n not in UP_ON_REQUEST or n in args.also]
    names = [n for n in (args.only or default) if n not in args.without]
    ports = {flag: getattr(args, _dest(flag)) for flag in UP_PORTS if getattr(args, _dest(flag)) is not None}
    # checked here: a service that cannot start is restarted every half second
    for flag, port in ports.items():
        if not 1 <= port <= 65535:
            raise CliError(f"up: {flag} must be a TCP port 1..65535, got {port}")
    shared_port = [flag for flag, port in ports.items() if list(ports.values()).count(port) > 1]
    if shared_port:
        raise CliError(f"up: {', '.join(shared_port)} are the same port {ports[shared_port[0]]}: "
                       "each needs one of its own")
    stop = threading.Event()
    with stop_signals(stop):
        return _run_up(args, names, stop)


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _run_up(args: argparse.Namespace, names: list[str], stop: threading.Event) -> int:
    env = {**os.environ, "INTAP_CONNECT": args.listen, "INTAP_MODE": "client"}
    if args.zenoh_namespace is not None:
        env["INTAP_NAMESPACE"] = args.zenoh_namespace
    namespace = settings_from_args(args).resolved().namespace
    # with INTAP_SECRETS set (docs/security.md), every service logs in as itself: its name is its identity
    secured = bool(os.environ.get("INTAP_SECRETS"))
    envs = {n: {**env, "INTAP_USER": n} if secured else env for n in names}
    flags: dict[str, list[str]] = {n: [] for n in names}
    for flag, (service, service_flag, _, _) in UP_PORTS.items():
        port = getattr(args, _dest(flag))
        if port is not None and service in flags:
            flags[service] += [service_flag, str(port)]
    commands = {n: [*SERVICE_CMD, n, *flags[n]] for n in names}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    with open_session(router_settings([args.listen])):
        login = f"; each logs in as itself with the secrets in {os.environ['INTAP_SECRETS']}" if secured else ""
        print(f"intap: router on {args.listen}, cell {namespace or '(no namespace)'}; "
              f"starting {', '.join(names) or 'no services'}{login}", flush=True)
        for n in names:
            procs[n] = subprocess.Popen(commands[n], env=envs[n])
        try:
            while not stop.is_set():
                for n, p in procs.items():
                    if p.poll() is not None and not stop.is_set():
                        print(f"intap: service {n} exited with code {p.returncode}; restarting", flush=True)
                        procs[n] = subprocess.Popen(commands[n], env=envs[n])
                stop.wait(0.5)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for n, p in procs.items():
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    print(f"intap: {n} did not stop in 10 s; killing it", flush=True)
                    p.kill()
        print("intap: all services stopped", flush=True)
    return 0


def _status(args: argparse.Namespace) -> int:
    with open_session(args) as s:
        names = alive_services(s)
        report: dict[str, Any] = {}
        for n in names:
            try:
                report[n] = call(s, keys.service_health(n), timeout=2.0)
            except RemoteError as e:
                report[n] = {"error": str(e)}
    expected = [n for n in SERVICES if n not in UP_ON_REQUEST]
    if args.json:
        print(json.dumps({"alive": names, "missing": [n for n in expected if n not in names],
                          "health": report}, indent=2))
        return 0
    for n in sorted(set(expected) | set(names)):
        h = report.get(n)
        if h is None:
            print(f"  {n:<12} DOWN")
            continue
        counters = h.get("counters", {})
        bad = sum(v for k, v in counters.items() if k.startswith(("rejected", "errors", "dropped")))
        print(f"  {n:<12} up {h.get('uptime_s', 0):8.1f} s   rejected/errors {bad}   "
              + ("missing: " + ", ".join(h["missing"]) if h.get("missing") else ""))
    return 0 if names else 1


def _printable(data: bytes) -> Any:
    """A payload as JSON can show it: the msgpack map (bytes as hex), else the bytes as text or hex."""
    def plain(v: Any) -> Any:
        if isinstance(v, bytes | bytearray):
            return {"bytes": len(v), "hex": bytes(v[:64]).hex() + ("..." if len(v) > 64 else "")}
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return v
    try:
        return plain(schema.unpack(data, schema.LARGE))
    except schema.SchemaError:
        try:
            return {"text": data.decode("utf-8")}
        except UnicodeDecodeError:
            return plain(data)


def _echo(args: argparse.Namespace) -> int:
    """Every message on the key, decoded (InTAP's payloads are msgpack maps: what a generic Zenoh tool prints
    as "not an UTF8 error"), one JSON line each with its key."""
    if args.count < 0:
        raise CliError(f"--count must be >= 0, got {args.count}")
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    stop = threading.Event()
    with stop_signals(stop), open_session(args) as s:
        sub = s.declare_subscriber(args.key, lambda smp: got.put((str(smp.key_expr), smp.payload.to_bytes())))
        print(f"intap: printing the messages on {args.key} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        n = 0
        try:
            while not stop.is_set() and (not args.count or n < args.count):
                try:
                    key, data = got.get(timeout=0.2)
                except queue.Empty:
                    continue
                print(json.dumps({"key": key, "msg": _printable(data)}), flush=True)
                n += 1
        finally:
            sub.undeclare()
    return 0


def _query(args: argparse.Namespace) -> int:
    """Each reply of a query, decoded: {"key", "reply"} or {"key", "error"} per line; 1 when none came."""
    try:
        query_args = json.loads(args.args) if args.args is not None else None
    except ValueError as e:
        raise CliError(f"--args is not JSON: {e}") from None
    if query_args is not None and not isinstance(query_args, dict):
        raise CliError("--args must be a JSON object, e.g. '{\"index\": 1}'")
    n = 0
    with open_session(args) as s:
        payload = schema.pack(query_args) if query_args else None
        for reply in s.get(args.key, payload=payload, timeout=args.timeout):
            ok = reply.ok is not None
            sample = reply.ok if ok else reply.err
            key = str(sample.key_expr) if ok else args.key
            print(json.dumps({"key": key, "reply" if ok else "error": _printable(sample.payload.to_bytes())}))
            n += 1
    if not n:
        print(f"intap: nothing answered {args.key} within {args.timeout:g} s", file=sys.stderr)
    return 0 if n else 1


def _parse_knobs(pairs: list[str]) -> dict[str, Any]:
    knobs: dict[str, Any] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            raise CliError(f"--knob expects NAME=VALUE, got {pair!r}")
        try:
            knobs[name] = json.loads(value)
        except json.JSONDecodeError:
            knobs[name] = value
    return knobs


def _teach(args: argparse.Namespace) -> int:
    if args.scenario is None and args.action is None:
        raise CliError("teach: give start, stop or --scenario NAME")
    with open_session(args) as s:
        if args.scenario:
            request = {"scenario": args.scenario, "seed": args.seed, **_parse_knobs(args.knob)}
            finals: list[dict[str, Any]] = []
            sub = subscribe_valid(s, keys.GRAPH_FINAL, finals.append)
            try:
                before = _health_counters(s)
                print(f"intap: the simulated person demonstrates '{args.scenario}' (seed {args.seed})...",
                      flush=True)
                try:
                    reply = call(s, keys.SIM_TEACHER, request, timeout=args.timeout)
                except RemoteError as e:
                    raise CliError(f"teach: {e.message}") from None
                demo = str(reply.get("demo_id", ""))
                print(f"intap: demonstration {demo} done: {reply.get('duration_s', 0):.1f} s, "
                      f"{len(reply.get('truth', []))} skills performed", flush=True)
                if args.scenario != "calibrate":
                    _report_demonstration(s, demo, finals, before)
            finally:
                sub.undeclare()
            return 0
        state = _latest_teach_state(s)
        recording = bool(state and state["recording"])
        if (args.action == "start") == recording:
            print(f"intap: already {'recording' if recording else 'stopped'}")
            return 0
        s.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": time.time(), "pedal": "teach"}))
        print(f"intap: teach pedal pressed ({'start' if args.action == 'start' else 'stop'} recording)")
    return 0


def _health_counters(session: Any) -> dict[str, dict[str, int]]:
    """The health counters of the running services that report losses, by service."""
    out = {}
    for name in set(LOSS_REPORTERS) & set(alive_services(session)):
        try:
            out[name] = dict(call(session, keys.service_health(name), timeout=HEALTH_WAIT_S).get("counters", {}))
        except RemoteError:
            continue
    return out


def _wait(cond: Any, timeout: float) -> Any:
    end = time.monotonic() + timeout
    while True:
        got = cond()
        if got or time.monotonic() > end:
            return got
        time.sleep(0.2)


def _report_demonstration(session: Any, demo: str, finals: list[dict[str, Any]],
                          before: dict[str, dict[str, int]]) -> None:
    """Print what was segmented and stored of demonstration `demo`, and everything lost on the way (the
    services' loss counters that grew meanwhile, graph/final's warnings)."""
    alive = set(alive_services(session))
    final = None
    if "segmenter" in alive:
        final = _wait(lambda: next((f for f in finals if f["demo_id"] == demo), None), FINAL_WAIT_S)
        if final is None:
            print(f"intap: no final graph of {demo} came within {FINAL_WAIT_S:g} s (see `intap status`)")
    else:
        print("intap: no segmenter is running: the demonstration was not segmented")
    if final is not None and "graph-store" in alive:
        def stored() -> list[dict[str, Any]]:
            try:
                return [x for x in call(session, keys.GRAPH_CURRENT)["skills"] if x["demo_id"] == demo]
            except RemoteError:
                return []
        kept = _wait(lambda: len(stored()) >= len(final["skills"]) and stored(), STORED_WAIT_S) or stored()
        found = len(final["skills"])
        print(f"intap: {len(kept)} skill{'s' if len(kept) != 1 else ''} stored in the task graph"
              + ("" if len(kept) == found else f" (the segmenter found {found})"))
    elif final is not None:
        print(f"intap: {len(final['skills'])} skills segmented; no graph store is running: none stored")
    after = _health_counters(session)
    lines = [f"{name}: {text}" for name in LOSS_REPORTERS if name in after and name in before
             for text in describe_losses(loss_counts(before[name], after[name]))]
    lines += [f"{name}: its health did not answer within {HEALTH_WAIT_S:g} s: what it lost is not known"
              for name in LOSS_REPORTERS if (name in before) != (name in after)]
    lines += [f"segmenter: {w}" for w in (final or {}).get("warnings", []) if f"segmenter: {w}" not in lines]
    if lines:
        print(f"intap: lost or worked around during demonstration {demo}:")
        for line in lines:
            print(f"intap:   {line}")
    else:
        print("intap: nothing was lost: every sample was taken")


def _latest_teach_state(session: Any, wait: float = 1.5) -> dict[str, Any] | None:
    got: list[dict[str, Any]] = []
    sub = subscribe_valid(session, keys.TEACH_STATE, got.append)
    end = time.monotonic() + wait
    while not got and time.monotonic() < end:
        time.sleep(0.05)
    sub.undeclare()
    return got[-1] if got else None
