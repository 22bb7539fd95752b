"""Robot messages into rows: one buffer per stream (`robot/ft`, `robot/pose`, `robot/gripper`).

`Stream` keeps one stream's samples as a growing float array, one row per message, time first
(`sample_row(key, msg)` gives that row: ft [t, f, tau], pose [t, p, q], gripper [t, width, status]). Every
service that turns the robot streams into arrays uses it, so the rules are the same everywhere:

- times increase: a sample at or before the latest time held (a duplicate, or one out of order) is not taken;
  `append` says so (False) and counts it in `refused`, and the caller decides what to tell the person;
- a jump of more than `max_gap` seconds between consecutive samples is a gap: listed in `gaps` as (time
  before, length) and kept (the samples on both sides are real);
- a time window: `since(t0)` (from the sample just before t0, which interpolation at t0 needs), `upto(t1)`,
  and `forget_before(t0)` to bound the memory of a service that only looks at the recent past.

`PreRoll` keeps the latest messages outside a demonstration, for the demonstration whose start is heard of late.

The array doubles when full (amortised O(1) per row), so a row costs one numpy store.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from shared import keys

#: values per row (time first) of each robot stream
WIDTH: dict[str, int] = {keys.ROBOT_FT: 7, keys.ROBOT_POSE: 8, keys.ROBOT_GRIPPER: 3}


def sample_row(key: str, msg: Mapping[str, Any]) -> list[float]:
    """The row of one validated `robot/ft|pose|gripper` message, time first."""
    t = float(msg["t"])
    if key == keys.ROBOT_FT:
        return [t, *msg["f"], *msg["tau"]]
    if key == keys.ROBOT_POSE:
        return [t, *msg["p"], *msg["q"]]
    if key == keys.ROBOT_GRIPPER:
        return [t, float(msg["width"]), float(msg["status"])]
    raise KeyError(f"{key}: not a robot sample stream (expected one of {', '.join(WIDTH)})")


class Rows:
    """A growing 2-D float array (amortised doubling); `view` is the filled part."""

    def __init__(self, width: int, capacity: int = 256) -> None:
        self._a = np.empty((max(capacity, 1), width))
        self.n = 0

    @property
    def width(self) -> int:
        return self._a.shape[1]

    def append(self, values: Sequence[float]) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = values
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        while self.n + len(rows) > len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n:self.n + len(rows)] = rows
        self.n += len(rows)

    def drop_first(self, k: int) -> None:
        """Forget the first k rows (the rest move to the front: the array does not grow with time)."""
        k = min(max(k, 0), self.n)
        if k:
            self._a[:self.n - k] = self._a[k:self.n]
            self.n -= k

    @property
    def view(self) -> np.ndarray:
        return self._a[:self.n]


class Stream(Rows):
    """One robot stream's samples in increasing time, rows [t, values...] (see the module text)."""

    def __init__(self, width: int, max_gap: float | None = None, capacity: int = 256) -> None:
        super().__init__(width, capacity)
        self.max_gap = max_gap
        self.last = -math.inf  # the latest time taken
        self.refused = 0  # samples not taken: time not after `last`
        #: (time before, length in s) of each jump of more than `max_gap`, in time order
        self.gaps: list[tuple[float, float]] = []

    @classmethod
    def of(cls, key: str, max_gap: float | None = None) -> Stream:
        return cls(WIDTH[key], max_gap)

    def append(self, values: Sequence[float]) -> bool:  # type: ignore[override]
        """Take one row (time first) if its time is after the latest; False (and counted) if not."""
        t, last, n = values[0], self.last, self.n
        if t <= last:
            self.refused += 1
            return False
        if self.max_gap is not None and n and t - last > self.max_gap:
            self.gaps.append((last, t - last))
        if n == len(self._a):  # (Rows.append inlined: this runs for every robot message)
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[n] = values
        self.n = n + 1
        self.last = t
        return True

    def extend(self, rows: np.ndarray) -> None:
        raise TypeError("Stream takes one sample at a time (append); Rows.extend is for derived rows")

    @property
    def t(self) -> np.ndarray:
        return self._a[:self.n, 0]

    @property
    def values(self) -> np.ndarray:
        return self._a[:self.n, 1:]

    def _before(self, t0: float) -> int:
        """The index of the last sample before t0 (0 if none)."""
        return max(int(np.searchsorted(self._a[:self.n, 0], t0)) - 1, 0)

    def since(self, t0: float) -> np.ndarray:
        """The rows from the last sample before t0 on (a view)."""
        return self._a[self._before(t0):self.n]

    def upto(self, t1: float) -> np.ndarray:
        """The rows with t <= t1 (a view)."""
        return self._a[:int(np.searchsorted(self._a[:self.n, 0], t1, side="right"))]

    def forget_before(self, t0: float) -> None:
        """Keep the rows from the last sample before t0 on."""
        self.drop_first(self._before(t0))


class PreRoll:
    """The latest robot messages (key, msg), kept outside any demonstration: a demonstration's start is
    often heard of after its first samples (Zenoh keeps no order across keys), and they are taken from here.

    Bounded by count (`max_messages`: the oldest go) and/or by time (`seconds`: a message more than that
    before the newest one added goes). Iterating gives the messages in arrival order."""

    def __init__(self, max_messages: int | None = None, seconds: float | None = None) -> None:
        self._q: deque[tuple[str, Mapping[str, Any]]] = deque(maxlen=max_messages)
        self.seconds = seconds

    def append(self, item: tuple[str, Mapping[str, Any]]) -> None:
        self._q.append(item)
        if self.seconds is not None:
            t = item[1]["t"]
            while self._q and t - self._q[0][1]["t"] > self.seconds:
                self._q.popleft()

    def clear(self) -> None:
        self._q.clear()

    def since(self, t0: float) -> list[tuple[str, Mapping[str, Any]]]:
        """The messages at or after t0, in arrival order."""
        return [(key, msg) for key, msg in self._q if msg["t"] >= t0]

    def __iter__(self) -> Iterator[tuple[str, Mapping[str, Any]]]:
        return iter(self._q)

    def __len__(self) -> int:
        return len(self._q)
