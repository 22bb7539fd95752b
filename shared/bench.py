"""The result of a benchmark of `intap bench` (ARCHITECTURE.md section 8): what each part's `bench` module
returns (the command and its list of benchmarks are `lab.bench`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Result:
    name: str
    value: float
    unit: str
    target: str  # e.g. "<= 1 ms"
    ok: bool
    detail: str = ""
