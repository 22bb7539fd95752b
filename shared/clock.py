"""The robot's time lines: which samples to take in time order, which are outliers, when the robot's clock restarted.

Every service that orders samples by their time `t` (the segmenter, the graph store, the viewer, the tool
estimator: through the service base's `time_checked` subscriptions) judges them with one `SampleClock`, so the
same sample is taken or refused everywhere. Zenoh keeps the order within a key, not across keys, so each robot
stream (`robot/ft`, `robot/pose`, `robot/gripper`) has a time line of its own:

- a sample a little after its stream's last one (`0 < step <= max_step_s`) continues the line and is taken (so
  one at most `max_step_s` ahead of its time is taken too, and the stream's samples until they pass it are
  rejected: a tenth of a second of them at worst);
- any other sample (back in time, a duplicate, or ahead by more than `max_step_s`) is held as the start of a
  possible new line. A sample that continues the old line again proves the held ones outliers: they are
  rejected (counted by the caller). So one sample 5 s in the past, 1000 s ahead or at t = 1e9 costs only itself;
- `confirm` consecutive held samples that follow each other make a new line. Its samples are taken (none is
  lost), in one of three ways: alone, where the new line agrees with the other streams' lines (this stream's
  old line was the odd one, e.g. its first sample was an outlier: its time goes back once, said in `jumps`) or
  jumps forward by at most `max_gap_s` (samples lost on the way); as a **restart** of the robot's clock once
  every stream has a new line (a restart moves every stream), or once one stream has held `max_held` samples
  while the others stayed silent; and not at all, as outliers, when one stream held `max_held` samples while
  the others went on (a clock of its own on one stream is not the robot's);
- other keys with a time (`teach/state`, `executor/status`: events, not periodic) may not go back on their key
  (two at one time are two events: the sim's periodic state and a pedal's change of it) nor lie more than
  `max_gap_s` ahead of the robot streams; a restart starts their lines afresh.

Only the samples say that the clock restarted: a liveliness token that goes and comes back says nothing about
the clock (a restarted router takes every token with it while the robot's clock goes on). The clock is pure: no
network, no wall time (a busy machine delays samples, it does not move their times).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Generic, TypeVar

from shared import keys

T = TypeVar("T")

#: the periodic robot streams, each on the robot's clock
ROBOT_STREAMS: tuple[str, ...] = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER)
BEHIND = "behind"
AHEAD = "ahead"


@dataclass(frozen=True)
class ClockSettings:
    """How far a sample may stray before it needs confirming, and what confirms it."""

    #: a step forward up to this continues a stream's line (streams of 10 Hz and more; 500 Hz: 50 periods). A
    #: sample ahead by less is taken, and the stream's samples until they pass it are rejected
    max_step_s: float = 0.1
    confirm: int = 5  # consecutive samples that make a new time line
    max_gap_s: float = 10.0  # a confirmed jump forward up to this is a gap in one stream, not a restart
    agree_s: float = 1.0  # a stream's new line this close to the other streams' is adopted alone
    max_held: int = 1000  # samples one stream holds while the other streams have not followed (2 s at 500 Hz)

    def __post_init__(self) -> None:
        if not (self.max_step_s > 0 and self.max_gap_s > 0 and self.agree_s >= 0 and self.confirm >= 1
                and self.max_held >= self.confirm):
            raise ValueError(f"unusable clock settings {self}")


@dataclass(frozen=True)
class Rejection(Generic[T]):
    """A sample refused: its stream, time and payload; `reason` is BEHIND or AHEAD of `reference`, the stream's
    time when it came."""

    key: str
    t: float
    item: T
    reason: str
    reference: float

    def describe(self) -> str:
        """In words, for a log line."""
        where = ("repeats the time of its stream" if self.t == self.reference else
                 f"lies {abs(self.t - self.reference):.6g} s {'behind' if self.reason == BEHIND else 'ahead of'} "
                 "its stream")
        return f"{self.key}: a sample at t={self.t:.6g} s {where} (t={self.reference:.6g} s): rejected as an outlier"


class Outcome(Generic[T]):
    """What one offered sample decided. The caller handles, in this order: `rejected` (count them), `restarted`
    (drop what belongs to the old time line), then `accepted` (deliver them: in time order per stream; after
    a restart the held samples of every stream, merged by time). `jumps`: the streams that moved to a new line
    alone, as (key, old line's time, new line's first time)."""

    __slots__ = ("accepted", "rejected", "restarted", "jumps")  # one per sample at 1500 Hz: kept light

    def __init__(self, accepted: list[tuple[str, T]] | None = None) -> None:
        self.accepted: list[tuple[str, T]] = [] if accepted is None else accepted
        self.rejected: list[Rejection[T]] = []
        self.restarted = False
        self.jumps: list[tuple[str, float, float]] = []


class _Line(Generic[T]):
    """One robot stream: its time line and the samples held as a possible new one."""

    __slots__ = ("last", "taken", "held", "others_taken")

    def __init__(self) -> None:
        self.last: float | None = None
        self.taken = 0  # samples taken on this stream so far
        self.held: list[tuple[float, T]] = []
        self.others_taken = 0  # the other streams' `taken` (summed) when the held samples began


class SampleClock(Generic[T]):
    """Judges the times of one robot's samples (see the module text); `T` is whatever the caller delivers."""

    def __init__(self, streams: Iterable[str] = ROBOT_STREAMS, settings: ClockSettings | None = None) -> None:
        self.settings = settings or ClockSettings()
        self._max_step = self.settings.max_step_s
        self._lines: dict[str, _Line[T]] = {k: _Line() for k in streams}
        self._events: dict[str, float] = {}

    @property
    def now(self) -> float | None:
        """The newest time taken on a robot stream, None before any."""
        times = [ln.last for ln in self._lines.values() if ln.last is not None]
        return max(times) if times else None

    def held(self) -> int:
        """Samples held as possible new lines."""
        return sum(len(ln.held) for ln in self._lines.values())

    def offer(self, key: str, t: float, item: T) -> Outcome[T]:
        """Judge one sample of `key` at time `t` (finite, as the schemas check)."""
        line = self._lines.get(key)
        if line is None:
            return self._event(key, t, item)
        last = line.last
        if last is None or 0.0 < t - last <= self._max_step:  # the common case: as lean as it gets
            out: Outcome[T] = Outcome([(key, item)])
            if line.held:
                self._reject_held(key, line, out)
            line.last = t
            line.taken += 1
            return out
        out = Outcome()
        s = self.settings
        if line.held and 0.0 < t - line.held[-1][0] <= s.max_step_s:
            line.held.append((t, item))
        else:
            self._reject_held(key, line, out)
            line.held = [(t, item)]
            line.others_taken = self._others_taken(key)
        if len(line.held) >= s.confirm:
            self._judge(key, line, out)
        return out

    # ---- internals ---------------------------------------------------------------------------------------
    def _event(self, key: str, t: float, item: T) -> Outcome[T]:
        out: Outcome[T] = Outcome()
        last, now = self._events.get(key), self.now
        if last is not None and t < last:
            out.rejected.append(Rejection(key, t, item, BEHIND, last))
        elif now is not None and t > now + self.settings.max_gap_s:
            out.rejected.append(Rejection(key, t, item, AHEAD, now))
        else:
            self._events[key] = t
            out.accepted.append((key, item))
        return out

    def _others_taken(self, key: str) -> int:
        return sum(ln.taken for k, ln in self._lines.items() if k != key)

    def _reject_held(self, key: str, line: _Line[T], out: Outcome[T]) -> None:
        ref = line.last if line.last is not None else 0.0
        out.rejected.extend(Rejection(key, t, item, BEHIND if t <= ref else AHEAD, ref) for t, item in line.held)
        line.held = []

    def _judge(self, key: str, line: _Line[T], out: Outcome[T]) -> None:
        """A confirmed new line on stream `key`: adopt it alone, restart the clock, wait, or reject it."""
        s = self.settings
        assert line.last is not None
        first, newest = line.held[0][0], line.held[-1][0]
        if line.last - s.max_step_s <= first <= line.last:
            return  # behind a sample taken a little ahead of its time: rejected once the stream passes it
        others = [ln.last for k, ln in self._lines.items() if k != key and ln.last is not None]
        agrees = bool(others) and abs(newest - max(others)) <= s.agree_s
        if agrees or line.last < first <= line.last + s.max_gap_s:
            out.jumps.append((key, line.last, first))
            out.accepted.extend((key, item) for _, item in line.held)
            line.taken += len(line.held)
            line.last, line.held = newest, []
            return
        active = [ln for ln in self._lines.values() if ln.last is not None]
        if all(len(ln.held) >= s.confirm for ln in active):
            self._restart(out)
        elif len(line.held) >= s.max_held:
            if self._others_taken(key) == line.others_taken:  # the other streams went silent meanwhile
                self._restart(out)
            else:
                self._reject_held(key, line, out)

    def _restart(self, out: Outcome[T]) -> None:
        held = sorted(((t, i, k, item) for i, (k, ln) in enumerate(self._lines.items()) for t, item in ln.held),
                      key=lambda x: (x[0], x[1]))
        for ln in self._lines.values():
            ln.taken += len(ln.held)
            ln.last = ln.held[-1][0] if ln.held else None
            ln.held = []
        self._events.clear()
        out.restarted = True
        out.accepted.extend((k, item) for _, _, k, item in held)
