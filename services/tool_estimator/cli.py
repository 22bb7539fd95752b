"""`intap tool`: estimate the tool of a recording and name an unknown one; `intap tool calibrate|name|show`
talk to the live tool estimator (`intap tool-estimator`). (`intap tool eval`, the estimator measured in
simulation, is `lab.tool_eval`.)"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared import keys
from shared.cli import CliError

log = logging.getLogger(__name__)


def add_commands(sub: argparse._SubParsersAction,
                 more: Callable[[argparse._SubParsersAction], None] | None = None) -> None:
    """The `tool` command; `more(subcommands)` adds further subcommands after `estimate` (`lab.tool_eval`'s
    `eval`, given where the parts meet)."""
    from shared.session import add_zenoh_args
    p = sub.add_parser("tool", help="estimate the tool in the gripper from the wrench")
    tsub = p.add_subparsers(dest="tool_cmd", required=True)
    e = tsub.add_parser("estimate", help="the tool(s) of one recording (.mcap or .csv)")
    e.add_argument("file", type=Path)
    e.add_argument("--registry", type=Path, help="tool registry JSON (default $INTAP_DATA/tools.json)")
    e.add_argument("--name", help="add the (single) unknown tool found to the registry under this name")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_estimate)
    if more is not None:
        more(tsub)
    c = tsub.add_parser("calibrate", help="the calibration motion: the tool estimator fits still poses alone")
    c.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for enough still poses")
    c.add_argument("--sim", action="store_true", help="(simulation) the simulated person makes the motion")
    c.add_argument("--seed", type=int, default=0, help="(with --sim) seed of the motion")
    c.add_argument("--tool", help="(with --sim) the simulator tool of the new cell (default: drawn from the seed)")
    c.add_argument("--json", action="store_true")
    add_zenoh_args(c)
    c.set_defaults(func=_calibrate)
    n = tsub.add_parser("name", help="add the unknown tool in use to the registry under NAME")
    n.add_argument("tool_name", metavar="NAME")
    add_zenoh_args(n)
    n.set_defaults(func=_name)
    w = tsub.add_parser("show", help="the tool estimator's current estimate")
    w.add_argument("--json", action="store_true")
    add_zenoh_args(w)
    w.set_defaults(func=_show)


def _registry(path: Path | None) -> tuple[list[Any], Path]:
    from services.tool_estimator.registry import default_path, load_registry
    path = default_path() if path is None else path
    return load_registry(path), path


def _estimate(args: argparse.Namespace) -> int:
    from services.tool_estimator.estimation import NotIdentifiable, estimate_tool_spans
    from services.tool_estimator.registry import UNKNOWN, add_tool, announcements, save_registry
    from shared.recording_files import read_recording
    registry, path = _registry(args.registry)
    rec = read_recording(args.file)
    try:
        fit, spans = estimate_tool_spans(rec)
    except NotIdentifiable as e:
        raise CliError(f"{args.file}: {e}") from None
    msgs = announcements(spans, registry)
    if args.name:
        unknown = [s for s, (_, m) in zip(spans, msgs, strict=True) if m["name"] == UNKNOWN]
        if len({s.load for s in unknown}) != 1:
            raise CliError(f"--name needs exactly one unknown tool in the recording, found {len(unknown)} spans")
        save_registry(add_tool(registry, args.name, unknown[0].load), path)
        msgs = [(t, {**m, "name": args.name} if m["name"] == UNKNOWN else m) for t, m in msgs]
    if args.json:
        print(json.dumps({"bias": fit.bias.round(5).tolist(), "tools": [m for _, m in msgs]}))
        return 0
    print(f"sensor bias f {fit.bias[:3].round(3).tolist()} N, tau {fit.bias[3:].round(4).tolist()} Nm")
    for (t, m), s in zip(msgs, spans, strict=True):
        print(f"{t:8.2f}..{s.t_end:8.2f} s  {m['name']:<24} {m['mass']:.3f} +- {m['mass_std']:.3f} kg  "
              f"com {np.round(np.array(m['com']) * 1000, 1).tolist()} mm")
    return 0


def _query(args: argparse.Namespace, key: str, request: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    from shared.service import RemoteError, call
    from shared.session import open_session
    with open_session(args) as session:
        try:
            return call(session, key, request, timeout=timeout)
        except RemoteError as e:
            raise CliError(f"tool: {e.message}") from None


def _tool_line(m: dict[str, Any]) -> str:
    std = m.get("com_std", [0.0] * 3)
    return (f"{m['name']}: {m['mass']:.4f} +- {m.get('mass_std', 0):.4f} kg, com "
            f"{np.round(np.array(m['com']) * 1000, 1).tolist()} +- {np.round(np.array(std) * 1000, 1).tolist()} mm")


def _calibrate(args: argparse.Namespace) -> int:
    import threading
    import time

    from shared.service import RemoteError, call
    from shared.session import open_session
    if not 0 < args.timeout <= 600:
        raise CliError("--timeout must be in (0, 600] s")
    out: dict[str, Any] = {}
    with open_session(args) as session:
        def ask() -> None:
            try:
                out["reply"] = call(session, keys.TOOL_CALIBRATE, {"timeout_s": args.timeout}, timeout=args.timeout + 5)
            except RemoteError as e:
                out["error"] = e.message
        th = threading.Thread(target=ask, daemon=True)
        th.start()
        if args.sim:
            time.sleep(0.3)  # the estimator has taken the request before the motion starts
            request = {"scenario": "calibrate", "seed": args.seed, **({"tool": args.tool} if args.tool else {})}
            try:
                call(session, keys.SIM_TEACHER, request, timeout=args.timeout)
            except RemoteError as e:
                raise CliError(f"tool calibrate: the simulated person: {e.message}") from None
        else:
            print("intap: hold the tool still in 5-6 orientations (level, tilted ~30 deg both ways about two axes), "
                  "about a second each", flush=True)
        th.join(args.timeout + 10)
    if "error" in out or "reply" not in out:
        raise CliError(f"tool calibrate: {out.get('error', 'no reply')}")
    r = out["reply"]
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"calibrated from {r['n_windows']} still poses: {_tool_line(r)}")
    print(f"sensor bias f {r['bias'][:3]} N, tau {r['bias'][3:]} Nm")
    return 0


def _name(args: argparse.Namespace) -> int:
    r = _query(args, keys.TOOL_NAME, {"name": args.tool_name})
    print(f"intap: added to the registry: {_tool_line(r['tool'])}")
    return 0


def _show(args: argparse.Namespace) -> int:
    r = _query(args, keys.TOOL_CURRENT, {})
    if args.json:
        print(json.dumps(r))
        return 0
    tool = r.get("tool")
    print(f"mode {r['mode']}, bias {r['bias_prior']}, {r['spans']} payload spans")
    print(_tool_line(tool) + f" (from t={tool['t']:.2f} s, {tool['reason']})" if tool else "no estimate yet")
    if tool and tool["name"] == "unknown":
        print(f"an unknown tool (nearest {tool.get('nearest')}): name it with `intap tool name NAME`")
    if "announced" in r:
        print(f"the cell announces {_tool_line(r['announced'])}; distance to the estimate {r.get('agreement')}")
    return 0
