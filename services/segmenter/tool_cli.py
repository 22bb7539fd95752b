"""`intap tool`: estimate the tool of a recording, name an unknown one, and measure the estimator in
simulation (accuracy against the announced tools, segmentation with estimated against announced tools);
`intap tool calibrate|name|show` talk to the live tool estimator (`intap tool-estimator`)."""

from __future__ import annotations

import argparse
import copy
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared import keys
from shared.cli import CliError
from shared.recording import Recording

log = logging.getLogger(__name__)


def add_commands(sub: argparse._SubParsersAction) -> None:
    from shared.session import add_zenoh_args
    p = sub.add_parser("tool", help="estimate the tool in the gripper from the wrench")
    tsub = p.add_subparsers(dest="tool_cmd", required=True)
    e = tsub.add_parser("estimate", help="the tool(s) of one recording (.mcap or .csv)")
    e.add_argument("file", type=Path)
    e.add_argument("--registry", type=Path, help="tool registry JSON (default $INTAP_DATA/tools.json)")
    e.add_argument("--name", help="add the (single) unknown tool found to the registry under this name")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_estimate)
    v = tsub.add_parser("eval", help="accuracy per tool and segmentation effect on simulated demonstrations")
    v.add_argument("--seeds", type=int, default=10, help="demonstrations per tool (seeds 0..N-1)")
    v.add_argument("--tools", default="gripper,gripper+camera,light-gripper,gripper+adapter",
                   help="comma-separated simulator tools (at least three for the goal)")
    v.add_argument("--scenarios", default="stamping,assembly,thesis-sequence",
                   help="comma-separated scenarios, cycled over the seeds")
    v.add_argument("--model", type=Path, help="segmentation model (default: the packaged one)")
    v.add_argument("--no-calibration", action="store_true", help="skip the calibration motions (one per seed)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=_eval)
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


@dataclass(frozen=True)
class SpanError:
    """One announced tool span against the estimate at its middle."""

    demo_id: str
    tool: str  # the simulator tool of the demonstration (the truth may hold an object besides)
    truth_name: str
    mass_rel_error: float  # (estimate - truth) / truth
    com_error_m: float  # |estimate - truth|
    recognised: str


def truth_errors(rec: Recording, announced: Sequence[tuple[float, dict[str, Any]]], tool: str = "") -> list[SpanError]:
    """For each span of the simulator's announced tools, the estimated tool in force at its middle (the
    first estimate for spans before any)."""
    truth = sorted(rec.tools, key=lambda x: x[0])
    est_t = [t for t, _ in announced]
    out = []
    for i, (t0, truth_tool) in enumerate(truth):
        t1 = truth[i + 1][0] if i + 1 < len(truth) else rec.ft_t[-1]
        k = max(0, int(np.searchsorted(est_t, 0.5 * (t0 + t1), side="right")) - 1)
        e = announced[k][1]
        out.append(SpanError(str(rec.meta.get("demo_id", "")), tool or str(rec.meta.get("tool", "")),
                             truth_tool["name"], e["mass"] / truth_tool["mass"] - 1,
                             float(np.linalg.norm(np.subtract(e["com"], truth_tool["com"]))), e["name"]))
    return out


def with_tools(rec: Recording, announced: Sequence[tuple[float, dict[str, Any]]]) -> Recording:
    """A copy of `rec` with its `robot/tool` announcements replaced."""
    out = copy.copy(rec)
    out.tools = [(t, dict(m)) for t, m in announced]
    return out


def _registry(path: Path | None) -> tuple[list[Any], Path]:
    from services.segmenter.tool_registry import default_path, load_registry
    path = default_path() if path is None else path
    return load_registry(path), path


def _estimate(args: argparse.Namespace) -> int:
    from services.segmenter.tool_estimation import NotIdentifiable, estimate_tool_spans
    from services.segmenter.tool_registry import UNKNOWN, add_tool, announcements, save_registry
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


def _figures(errors: Sequence[SpanError]) -> dict[str, Any]:
    """Accuracy figures of a set of spans against the 3 % / 5 mm goal."""
    if not errors:
        return {"spans": 0}
    mass = np.abs([e.mass_rel_error for e in errors])
    com = np.array([e.com_error_m for e in errors])
    return {"spans": len(errors), "mass_within_3pct": round(float(np.mean(mass < 0.03)), 4),
            "com_within_5mm": round(float(np.mean(com < 0.005)), 4),
            "both": round(float(np.mean((mass < 0.03) & (com < 0.005))), 4),
            "mass_rel_error_max": round(float(mass.max()), 4), "com_error_mm_max": round(float(com.max() * 1000), 2),
            "mass_rel_error_p95": round(float(np.percentile(mass, 95)), 4),
            "com_error_mm_p95": round(float(np.percentile(com, 95) * 1000), 2)}


def _per_tool(errors: Sequence[SpanError], tools: Sequence[str]) -> dict[str, Any]:
    """Per tool: every span, and apart the spans of the tool alone and those holding an object."""
    out = {}
    for tool in tools:
        mine = [e for e in errors if e.tool == tool]
        out[tool] = {"all": _figures(mine), "tool_alone": _figures([e for e in mine if e.truth_name == tool]),
                     "holding_object": _figures([e for e in mine if e.truth_name != tool])}
    return out


def _segmentation(recorded: Sequence[Recording], estimated: Sequence[Recording], model: Any) -> dict[str, Any]:
    from services.segmenter.evaluate import evaluate_model
    a = evaluate_model(recorded, model).report()["methods"]["combined"]
    b = evaluate_model(estimated, model).report()["methods"]["combined"]
    return {"announced": {"f1_strict": a["f1_strict"], "mean_diagonal": a["mean_diagonal"]},
            "estimated": {"f1_strict": b["f1_strict"], "mean_diagonal": b["mean_diagonal"]},
            "f1_drop": round(a["f1_strict"] - b["f1_strict"], 4),
            "mean_diagonal_drop": round(a["mean_diagonal"] - b["mean_diagonal"], 4)}


def _eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.segmenter.cli import _load
    from services.segmenter.tool_estimation import NotIdentifiable, estimate_tool_spans
    from services.segmenter.tool_registry import announcements, simulator_tools
    from services.sensor_sim.simulate import simulate
    from services.tool_estimator.core import LiveToolEstimator
    from services.tool_estimator.offline import replay, simulate_calibration
    tools = [t for t in args.tools.split(",") if t]
    scenarios = [s for s in args.scenarios.split(",") if s]
    if args.seeds < 1 or not tools or not scenarios:
        raise CliError("need --seeds >= 1, at least one tool and one scenario")
    model = _load(args.model)
    registry = simulator_tools()
    recorded: list[Recording] = []
    estimated: dict[str, list[Recording]] = {"offline": [], "live": []}
    errors: dict[str, list[SpanError]] = {"offline": [], "live": [], "calibration": []}
    failures = []
    with tqdm(total=len(tools) * args.seeds, desc="demonstrations", unit="demo", leave=False) as bar:
        for tool in tools:
            for seed in range(args.seeds):
                rec = simulate(scenarios[seed % len(scenarios)], seed, tool=tool)
                try:
                    _, spans = estimate_tool_spans(rec)
                    offline = announcements(spans, registry)
                except NotIdentifiable as e:
                    failures.append({"tool": tool, "seed": seed, "method": "offline", "error": str(e)})
                    offline = []
                live = [(m["t"], m) for m in replay(LiveToolEstimator(registry), rec)]
                if not live:
                    failures.append({"tool": tool, "seed": seed, "method": "live", "error": "no estimate"})
                if offline and live:
                    recorded.append(rec)
                    for method, msgs in (("offline", offline), ("live", live)):
                        errors[method] += truth_errors(rec, msgs, tool)
                        estimated[method].append(with_tools(rec, msgs))
                if not args.no_calibration:
                    cal = simulate_calibration(seed, tool)
                    est = LiveToolEstimator(registry)
                    replay(est, cal, calibrate_at=float(cal.ft_t[0]))
                    if est.calibration is None or est.calibration.fit is None:
                        failures.append({"tool": tool, "seed": seed, "method": "calibration",
                                         "error": est.calibration.last_error if est.calibration else "not started"})
                    else:
                        r = est.calibration_result()
                        errors["calibration"] += truth_errors(cal, [(r["t"], r)], tool)
                bar.update(1)
    report: dict[str, Any] = {"demos": len(recorded), "tools": tools, "seeds": args.seeds, "failures": failures}
    for method in ("offline", "live", "calibration"):
        errs = errors[method]
        if not errs:
            continue
        known = [e for e in errs if e.truth_name in {t.name for t in registry}]
        report[method] = {
            "overall": _figures(errs), "per_tool": _per_tool(errs, tools),
            "recognised_correctly": round(float(np.mean([e.recognised == e.truth_name for e in known])), 4)
            if known else None,
            "worst": [{"demo": e.demo_id, "tool": e.truth_name, "mass_rel_error": round(e.mass_rel_error, 4),
                       "com_error_mm": round(e.com_error_m * 1000, 1), "recognised": e.recognised}
                      for e in sorted(errs, key=lambda e: -max(abs(e.mass_rel_error) / 0.03,
                                                               e.com_error_m / 0.005))[:5]]}
        if method != "calibration":
            report[method]["segmentation"] = _segmentation(recorded, estimated[method], model)
    if args.json:
        print(json.dumps(report))
        return 0
    print(json.dumps(report, indent=1))
    return 0
