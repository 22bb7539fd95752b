"""`intap bench`: the performance targets of ARCHITECTURE.md section 8, measured on this machine.

Each part contributes benchmarks in its `bench` module as `BENCHES: dict[name, fn]`; a benchmark returns a
`shared.bench.Result`. Benchmarks live here, never in timed test assertions. The benchmarks that run
several parts together (the segmenter on simulated demonstrations, the live system) are in `lab/`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from tqdm import tqdm

from shared.bench import Result


def _modules() -> tuple[Any, ...]:
    """The modules that contribute benchmarks, in the order they run (imported here: only `intap bench`
    pays for the simulator and the viewer)."""
    from lab import bench_segmenter, bench_system
    from services.sensor_sim import bench as sim_bench
    from services.viewer import bench as viewer_bench

    return (sim_bench, bench_segmenter, viewer_bench, bench_system)


def collect(optional: bool = False) -> dict[str, Callable[[], Result]]:
    """The benchmarks of every part; with `optional`, also the heavy ones a module lists in `OPTIONAL_BENCHES`
    (run only when named with `--only`, e.g. `intap bench --only load`)."""
    benches: dict[str, Callable[[], Result]] = {}
    for module in _modules():
        benches.update(module.BENCHES)
        if optional:
            benches.update(getattr(module, "OPTIONAL_BENCHES", {}))
    return benches


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure the performance targets (docs/contract.md section 8)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks")
    p.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    p.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    benches = collect(optional=bool(args.list or args.only))
    if args.list:
        default = collect()
        print("\n".join(n if n in default else f"{n} (optional: only with --only)" for n in benches))
        return 0
    if args.only:
        unknown = set(args.only) - set(benches)
        if unknown:
            raise ValueError(f"unknown benchmark(s): {', '.join(sorted(unknown))}; see `intap bench --list`")
        benches = {k: v for k, v in benches.items() if k in args.only}
    results = []
    for fn in tqdm(benches.values(), desc="bench", unit="bench", disable=args.json or None):
        t = time.perf_counter()
        r = fn()
        r.detail = (r.detail + " " if r.detail else "") + f"(took {time.perf_counter() - t:.1f} s)"
        results.append(r)
    if args.json:
        print(json.dumps([asdict(r) for r in results], indent=2))
    else:
        for r in results:
            mark = "ok  " if r.ok else "MISS"
            print(f"{mark} {r.name:<40} {r.value:12.3f} {r.unit:<8} target {r.target:<14} {r.detail}",
                  file=sys.stdout)
    return 0 if all(r.ok for r in results) else 1
