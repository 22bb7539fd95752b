"""A stored demonstration for the time-line view's tests (issue 24): a recording's skills (its truth, as the
segmenter would store them) appended to a graph store file with their samples, through the store's own code."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from services.graph_store import samples as smp
from services.graph_store.store import GraphStore
from shared.recording import Recording

#: the README's stamping demonstration
STAMPING_SEED = 3


@functools.cache
def stamping() -> Recording:
    """The simulated person's stamping demonstration (real MuJoCo; about 10 s on this machine, once per run)."""
    from services.sensor_sim.simulate import simulate

    return simulate("stamping", STAMPING_SEED)


def store_demo(db: Path, rec: Recording, demo_id: str, skills: list[dict[str, Any]] | None = None) -> list[dict]:
    """Append `rec` to the store in `db` as demonstration `demo_id`, one skill per entry of `skills`
    ({label, t_start, t_end}; default: the recording's truth) with its slice of the samples; returns the skills."""
    skills = [{k: s[k] for k in ("label", "t_start", "t_end")} for s in (skills or rec.truth)]
    store = GraphStore(db)
    try:
        store.append_demo(demo_id, skills, [smp.slice_samples(rec, s["t_start"], s["t_end"]) for s in skills])
    finally:
        store.close()
    return skills


def clipped(rec: Recording, t0: float, t1: float) -> Recording:
    """The samples of `rec` with t0 <= t <= t1 (what the store keeps of the skills spanning t0..t1)."""
    return smp.slice_samples(rec, t0, t1)
