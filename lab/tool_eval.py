"""`intap tool eval`: the tool estimator measured in simulation: accuracy per tool against the tools the
simulator announces (offline, live and from the calibration motion), and the segmentation with estimated
against announced tools. It runs the simulator, the tool estimator and the segmenter together.
"""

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

from shared.cli import CliError
from shared.recording import Recording

log = logging.getLogger(__name__)


def add_commands(tool_sub: argparse._SubParsersAction) -> None:
    """`eval` among the subcommands of `intap tool` (`services.tool_estimator.cli.add_commands`)."""
    v = tool_sub.add_parser("eval", help="accuracy per tool and segmentation effect on simulated demonstrations")
    v.add_argument("--seeds", type=int, default=10, help="demonstrations per tool (seeds 0..N-1)")
    v.add_argument("--tools", default="gripper,gripper+camera,light-gripper,gripper+adapter",
                   help="comma-separated simulator tools (at least three for the goal)")
    v.add_argument("--scenarios", default="stamping,assembly,thesis-sequence",
                   help="comma-separated scenarios, cycled over the seeds")
    v.add_argument("--model", type=Path, help="segmentation model (default: the packaged one)")
    v.add_argument("--no-calibration", action="store_true", help="skip the calibration motions (one per seed)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=_eval)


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

    from lab.tool_offline import replay, simulate_calibration
    from services.segmenter.cli import _load
    from services.sensor_sim.simulate import simulate
    from services.tool_estimator.core import LiveToolEstimator
    from services.tool_estimator.estimation import NotIdentifiable, estimate_tool_spans
    from services.tool_estimator.registry import announcements, simulator_tools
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
