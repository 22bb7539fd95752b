"""The raw samples of the demonstration in progress, asked of the services that buffer them (issue 19).

A service that joins a demonstration late (restarted, or started after it began) hears of it from the periodic
`teach/state`, whose `t_start` says where it began; the samples it missed are held by the other services that
buffer the demonstration: the graph store (for the skills' samples) and the segmenter (for its online core).
Each answers `teach/samples/<service>` with what it holds of that demonstration; `fetch` asks all of them
(`teach/samples/*`, a read-only query) and keeps the reply that reaches back furthest.

The arrays travel as raw float64 little-endian bytes, one per array (`to_blobs`), the same form the store
keeps on disk: a minute at 500 Hz is about 4 MB, decoded without a per-sample loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from shared import keys, schema
from shared.recording import Recording

#: array name -> columns per row (the times have one)
COLUMNS: dict[str, int] = {"ft_t": 1, "ft": 6, "pose_t": 1, "pose": 7, "grip_t": 1, "grip": 2}
#: the (times, values) pairs of a Recording
STREAMS: tuple[tuple[str, str], ...] = (("ft_t", "ft"), ("pose_t", "pose"), ("grip_t", "grip"))
_LE_F8 = np.dtype("<f8")
#: a late joiner asks for the samples it missed when the demonstration began more than this before its first
#: sample (s): the pre-roll covers a start heard of a little late
MISSED_S = 0.05
FETCH_TIMEOUT_S = 3.0


def to_blobs(rec: Recording) -> dict[str, bytes]:
    """Each array as raw float64 little-endian bytes."""
    return {name: np.ascontiguousarray(getattr(rec, name), dtype=_LE_F8).tobytes() for name in COLUMNS}


def from_blobs(blobs: Mapping[str, bytes], tool: dict[str, Any] | None) -> Recording:
    """The Recording of `to_blobs`' arrays; ValueError for a blob that is not whole rows of float64."""
    arrays = {}
    for name, cols in COLUMNS.items():
        raw = blobs[name]
        if not isinstance(raw, bytes | bytearray) or len(raw) % (8 * cols):
            raise ValueError(f"{name}: expected whole rows of {cols} float64 values")
        a = np.frombuffer(raw, dtype=_LE_F8).astype(float)
        arrays[name] = a if cols == 1 else a.reshape(-1, cols)
    return Recording(**arrays, tools=[(0.0, tool)] if tool is not None else [])


def samples_reply(demo_id: str, t_start: float, rec: Recording) -> dict[str, Any]:
    """The reply of `teach/samples/<service>`: the demonstration's samples held, and the tools announced."""
    return {"demo_id": demo_id, "t_start": float(t_start), **to_blobs(rec),
            "tools": [[float(t), dict(tool)] for t, tool in rec.tools]}


def read_reply(msg: Mapping[str, Any]) -> Recording:
    """The Recording of a `teach/samples` reply, checked: whole rows, finite values, times in order per stream,
    as long as their values; ValueError says what is wrong."""
    rec = from_blobs(msg, None)
    for tname, vname in STREAMS:
        t, v = getattr(rec, tname), getattr(rec, vname)
        if len(t) != len(v):
            raise ValueError(f"{tname} has {len(t)} times for {len(v)} rows of {vname}")
        if not (np.isfinite(t).all() and np.isfinite(v).all()):
            raise ValueError(f"{vname}: a value is not finite")
        if len(t) > 1 and not (np.diff(t) > 0).all():
            raise ValueError(f"{tname}: the times are not increasing")
    tools = msg.get("tools", [])
    if not isinstance(tools, list):
        raise ValueError("tools: expected a list of [t, tool]")
    for entry in tools:
        if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[1], dict)
                and isinstance(entry[0], int | float) and math.isfinite(entry[0])):
            raise ValueError("tools: expected a list of [t, tool]")
        rec.tools.append((float(entry[0]), entry[1]))
    return rec


@dataclass
class Held:
    """What one service held of a demonstration: its samples, and where they begin."""

    service: str
    rec: Recording

    @property
    def first(self) -> float:
        """The time of the earliest sample held (inf: none)."""
        return min((float(getattr(self.rec, t)[0]) for t, _ in STREAMS[:2] if len(getattr(self.rec, t))),
                   default=math.inf)


def missed(t_start: float, first_t: float | None) -> bool:
    """Whether a service whose first sample of a demonstration is at `first_t` (None: none yet) missed part of
    one that began at `t_start`."""
    return first_t is None or first_t - t_start > MISSED_S


def fetch(session: zenoh.Session, demo_id: str, *, not_from: str,
          timeout: float = FETCH_TIMEOUT_S) -> tuple[Held | None, list[str]]:
    """Ask every service that buffers the demonstration in progress for its samples of `demo_id`; the reply
    (not from `not_from`, the asking service) that reaches back furthest, or None; and the problems met (a
    refused or malformed reply), in words."""
    best: Held | None = None
    problems: list[str] = []
    # REMOTE: the asking service's own queryable (its worker is the one waiting here) is not asked
    replies = session.get(keys.teach_samples("*"), payload=schema.pack({"demo_id": demo_id}), timeout=timeout,
                          allowed_destination=zenoh.Locality.REMOTE)
    for reply in replies:
        if reply.ok is None:
            try:
                err = schema.unpack(reply.err.payload.to_bytes(), schema.LARGE)
                if err.get("error") != "unknown_demo":
                    problems.append(f"{err.get('error')}: {err.get('message', '')}"[:200])
            except schema.SchemaError:
                problems.append(reply.err.payload.to_bytes().decode("utf-8", "replace")[:200])
            continue
        service = str(reply.ok.key_expr).rsplit("/", 1)[-1]
        if service == not_from:
            continue
        try:
            msg = schema.unpack(reply.ok.payload.to_bytes(), schema.LARGE)
            if msg.get("demo_id") != demo_id:
                raise ValueError(f"it answered for demonstration {msg.get('demo_id')!r}")
            held = Held(service, read_reply(msg))
        except (schema.SchemaError, ValueError, KeyError) as e:
            problems.append(f"the reply of {service} was refused: {e}"[:200])
            continue
        if best is None or held.first < best.first:
            best = held
    return best, problems


def before(rec: Recording, until: dict[str, float]) -> Recording:
    """The samples of `rec` earlier than `until[stream]` (per times array name; absent: all), and its tools."""
    out: dict[str, np.ndarray] = {}
    for tname, vname in STREAMS:
        t = getattr(rec, tname)
        n = int(np.searchsorted(t, until.get(tname, math.inf), "left"))
        out[tname], out[vname] = t[:n], getattr(rec, vname)[:n]
    return Recording(**out, tools=list(rec.tools))
