"""`intap tool`: estimate the tool of a recording, name an unknown one, and measure the estimator in
simulation (accuracy against the announced tools, segmentation with estimated against announced tools)."""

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


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tool", help="estimate the tool in the gripper from the wrench")
    tsub = p.add_subparsers(dest="tool_cmd", required=True)
    e = tsub.add_parser("estimate", help="the tool(s) of one recording (.mcap or .csv)")
    e.add_argument("file", type=Path)
    e.add_argument("--registry", type=Path, help="tool registry JSON (default $INTAP_DATA/tools.json)")
    e.add_argument("--name", help="add the (single) unknown tool found to the registry under this name")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_estimate)
    v = tsub.add_parser("eval", help="accuracy and segmentation effect on simulated demonstrations")
    v.add_argument("--seeds", type=int, default=10, help="demonstrations per tool (seeds 0..N-1)")
    v.add_argument("--tools", default="gripper,gripper+camera,light-gripper,gripper+adapter",
                   help="comma-separated simulator tools")
    v.add_argument("--scenarios", default="stamping,assembly,thesis-sequence",
                   help="comma-separated scenarios, cycled over the seeds")
    v.add_argument("--model", type=Path, help="segmentation model (default: the packaged one)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=_eval)


@dataclass(frozen=True)
class SpanError:
    """One announced tool span against the estimate at its middle."""

    demo_id: str
    truth_name: str
    mass_rel_error: float  # (estimate - truth) / truth
    com_error_m: float  # |estimate - truth|
    recognised: str


def truth_errors(rec: Recording, announced: Sequence[tuple[float, dict[str, Any]]]) -> list[SpanError]:
    """For each span of the simulator's announced tools, the estimated tool in force at its middle."""
    truth = sorted(rec.tools, key=lambda x: x[0])
    est_t = [t for t, _ in announced]
    out = []
    for i, (t0, tool) in enumerate(truth):
        t1 = truth[i + 1][0] if i + 1 < len(truth) else rec.ft_t[-1]
        k = max(0, int(np.searchsorted(est_t, 0.5 * (t0 + t1), side="right")) - 1)
        e = announced[k][1]
        out.append(SpanError(str(rec.meta.get("demo_id", "")), tool["name"], e["mass"] / tool["mass"] - 1,
                             float(np.linalg.norm(np.subtract(e["com"], tool["com"]))), e["name"]))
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


def _eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.segmenter.cli import _load
    from services.segmenter.evaluate import evaluate_model
    from services.segmenter.tool_estimation import NotIdentifiable, estimate_tool_spans
    from services.segmenter.tool_registry import announcements, simulator_tools
    from services.sensor_sim.simulate import simulate
    tools = [t for t in args.tools.split(",") if t]
    scenarios = [s for s in args.scenarios.split(",") if s]
    if args.seeds < 1 or not tools or not scenarios:
        raise CliError("need --seeds >= 1, at least one tool and one scenario")
    model = _load(args.model)
    registry = simulator_tools()
    recorded, estimated, errors, failures = [], [], [], []
    for tool in tqdm(tools, desc="tools", unit="tool", leave=False):
        for seed in range(args.seeds):
            rec = simulate(scenarios[seed % len(scenarios)], seed, tool=tool)
            try:
                _, spans = estimate_tool_spans(rec)
            except NotIdentifiable as e:
                failures.append({"tool": tool, "seed": seed, "error": str(e)})
                continue
            msgs = announcements(spans, registry)
            errors += truth_errors(rec, msgs)
            recorded.append(rec)
            estimated.append(with_tools(rec, msgs))
    mass = np.abs([e.mass_rel_error for e in errors])
    com = np.array([e.com_error_m for e in errors])
    base_name = [e.truth_name in {t.name for t in registry} for e in errors]
    rep_a = evaluate_model(recorded, model).report()["methods"]["combined"]
    rep_b = evaluate_model(estimated, model).report()["methods"]["combined"]
    report = {
        "demos": len(recorded), "spans": len(errors), "failures": failures,
        "mass_rel_error": {"max": float(mass.max()), "p95": float(np.percentile(mass, 95)),
                           "within_3pct": float(np.mean(mass < 0.03))},
        "com_error_mm": {"max": float(com.max() * 1000), "p95": float(np.percentile(com, 95) * 1000),
                         "within_5mm": float(np.mean(com < 0.005))},
        "recognised_correctly": float(np.mean([e.recognised == e.truth_name for e, b in
                                               zip(errors, base_name, strict=True) if b])),
        "held_object_spans_unknown": float(np.mean([e.recognised == "unknown" for e, b in
                                                    zip(errors, base_name, strict=True) if not b])),
        "worst": [{"demo": e.demo_id, "tool": e.truth_name, "mass_rel_error": round(e.mass_rel_error, 4),
                   "com_error_mm": round(e.com_error_m * 1000, 1), "recognised": e.recognised}
                  for e in sorted(errors, key=lambda e: -max(abs(e.mass_rel_error) / 0.03,
                                                             e.com_error_m / 0.005))[:8]],
        "segmentation": {
            "announced": {"f1_strict": rep_a["f1_strict"], "mean_diagonal": rep_a["mean_diagonal"]},
            "estimated": {"f1_strict": rep_b["f1_strict"], "mean_diagonal": rep_b["mean_diagonal"]}},
    }
    if args.json:
        print(json.dumps(report))
        return 0
    print(json.dumps(report, indent=1))
    return 0
