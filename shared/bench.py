"""`intap bench`: the performance targets of ARCHITECTURE.md section 8, measured on this machine.

Each part contributes benchmarks in its `bench` module as `BENCHES: dict[name, fn]`; a benchmark returns a
`Result`. Benchmarks live here, never in timed test assertions.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from tqdm import tqdm

BENCH_MODULES: tuple[str, ...] = (
    "services.sensor_sim.bench",
    "services.segmenter.bench",
    "services.graph_store.bench",
    "services.executor.bench",
    "services.viewer.bench",
    "shared.bench_system",
)


@dataclass
class Result:
    name: str
    value: float
    unit: str
    target: str  # e.g. "<= 1 ms"
    ok: bool
    detail: str = ""


def collect(optional: bool = False) -> dict[str, Callable[[], Result]]:
    """The benchmarks of every part; with `optional`, also the heavy ones a module lists in `OPTIONAL_BENCHES`
    (run only when named with `--only`, e.g. `intap bench --only load`)."""
    benches: dict[str, Callable[[], Result]] = {}
    for name in BENCH_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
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
