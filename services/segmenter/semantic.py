"""Semantic segmentation (thesis 3.1.1): the flags, the conditions of table 3.2 and the state machine of
algorithm 1.

Flags per 50 Hz sample: OpenGripper (width > 0.6), HoldingObject (gripper status, the last value held
while the gripper moves), GripperMoving (status 0: the gripper's own report; a width that changes while
the gripper reports no motion is the fingers yielding to a contact, not a gripper action) and Contact
(|F| > 5 N or |tau| > 2 Nm, see `ContactRule`). Each skill is IDLE until its preconditions (and
over-all conditions) hold, then ACTIVE until its postconditions hold (DONE: a segment) or its over-all
conditions fail (back to IDLE). After a DONE every skill is reset and the next skill may start at the
same sample, so segments tile the time.

Two readings of the table that the thesis leaves open, chosen here and kept selectable:
- Move's postconditions "GripperMoving Contact" mean either one (else no Move could ever end).
- `contact_ends_on_gripper` (default on): a Contact skill also ends (DONE) when the gripper starts
  moving, like Move; the thesis's strict reading (`False`) drops such a contact segment, which loses a
  Peg-in-hole that is still pressed when the gripper opens.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from shared.skills import CLOSE_GRIPPER, CONTACT, MOVE, OPEN_GRIPPER, PICK, PLACE

OPEN_THRESHOLD = 0.6
FORCE_THRESHOLD = 5.0  # N
TORQUE_THRESHOLD = 2.0  # Nm

FLAG_NAMES = ("open", "holding", "moving", "contact")


class Segment(NamedTuple):
    """A labelled part of a recording in 50 Hz sample indices, `end` exclusive."""

    start: int
    end: int
    label: str


class Flags(NamedTuple):
    open: np.ndarray
    holding: np.ndarray
    moving: np.ndarray
    contact: np.ndarray


def contact_flag(wrench: np.ndarray, force: float = FORCE_THRESHOLD,
                 torque: float = TORQUE_THRESHOLD) -> np.ndarray:
    """|F| > force or |tau| > torque per sample of an (n, 6) wrench (thesis: 5 N, 2 Nm)."""
    return ((np.linalg.norm(wrench[:, :3], axis=1) > force)
            | (np.linalg.norm(wrench[:, 3:], axis=1) > torque))


@dataclass(frozen=True)
class ContactRule:
    """When the Contact flag is set. The thesis: |F| > 5 N or |tau| > 2 Nm, sample by sample.

    With `release_*` set (the default here), a contact lasts until the wrench falls below these lower
    levels (hysteresis: no flicker while a Slide's force varies around 5 N), and it starts where the
    wrench first rose above them if it reaches the thresholds within `lookahead` samples (a slowly
    rising Peg-in-hole force is flagged from its onset). The online flag of a sample is then known
    `lookahead` samples later.
    """

    force: float = FORCE_THRESHOLD
    torque: float = TORQUE_THRESHOLD
    release_force: float | None = 2.0
    release_torque: float | None = 0.8
    lookahead: int = 15

    @classmethod
    def thesis(cls) -> ContactRule:
        return cls(release_force=None, release_torque=None, lookahead=0)

    def levels(self, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(above the thresholds, above the release levels) per sample."""
        high = contact_flag(wrench, self.force, self.torque)
        if self.release_force is None or self.release_torque is None:
            return high, high
        return high, high | contact_flag(wrench, self.release_force, self.release_torque)

    def delay(self) -> int:
        return self.lookahead if self.release_force is not None else 0


def contact_from_levels(high: np.ndarray, low: np.ndarray, lookahead: int) -> np.ndarray:
    """The Contact flag of samples that start a recording or a run of `low` (see `ContactRule`): a sample
    above the release level is in contact if its run of such samples reached the thresholds before it or
    reaches them within `lookahead` samples after it. Exact for the samples `lookahead` before the end."""
    n = len(high)
    idx = np.arange(n)
    run_start = np.where(low & ~np.concatenate([[False], low[:-1]]), idx, 0)
    np.maximum.accumulate(run_start, out=run_start)
    last_high = np.where(high, idx, -1)
    np.maximum.accumulate(last_high, out=last_high)
    seen = last_high >= run_start
    brk = np.where(~low, idx, n)
    run_end = np.minimum.accumulate(brk[::-1])[::-1]
    next_high = np.where(high, idx, n)
    next_high = np.minimum.accumulate(next_high[::-1])[::-1]
    ahead = (next_high <= idx + lookahead) & (next_high < run_end)
    return low & (seen | ahead)


def compute_flags(width: np.ndarray, status: np.ndarray, contact: np.ndarray,
                  prev_holding: bool = False) -> Flags:
    """The four flags of consecutive samples (`contact` from `contact_from_levels`); `prev_holding`
    carries the HoldingObject flag of the sample before the first (False at the start of a recording),
    so a stream can be flagged piece by piece."""
    moving = status == 0
    known = status != 0
    idx = np.where(known, np.arange(len(status)), -1)
    np.maximum.accumulate(idx, out=idx)
    holding = np.where(idx >= 0, status[np.maximum(idx, 0)] == 1, prev_holding)
    return Flags(width > OPEN_THRESHOLD, holding, moving, contact)


Condition = Mapping[str, bool]


@dataclass(frozen=True)
class SemanticSkill:
    """One row of table 3.2: conditions as {flag: required value}; `post` lists alternatives."""

    name: str
    pre: Condition
    overall: Condition = field(default_factory=dict)
    post: tuple[Condition, ...] = ()


def skill_table(contact_ends_on_gripper: bool = True) -> tuple[SemanticSkill, ...]:
    """Table 3.2 (gripper skills first: they and Move end together when the gripper starts moving)."""
    contact_post: tuple[Condition, ...] = ({"contact": False},)
    if contact_ends_on_gripper:
        contact_post += ({"moving": True},)
    return (
        SemanticSkill(PICK, {"holding": False, "open": True, "moving": True},
                      post=({"holding": True, "open": False, "moving": False},)),
        SemanticSkill(PLACE, {"holding": True, "open": False, "moving": True},
                      post=({"holding": False, "open": True, "moving": False},)),
        SemanticSkill(CLOSE_GRIPPER, {"holding": False, "open": True, "moving": True},
                      post=({"holding": False, "open": False, "moving": False},)),
        SemanticSkill(OPEN_GRIPPER, {"holding": False, "open": False, "moving": True},
                      post=({"holding": False, "open": True, "moving": False},)),
        SemanticSkill(MOVE, {}, {"moving": False, "contact": False}, ({"moving": True}, {"contact": True})),
        SemanticSkill(CONTACT, {"contact": True}, {"contact": True, "moving": False}, contact_post),
    )


def _holds(cond: Condition, flags: Mapping[str, bool]) -> bool:
    return all(flags[k] == v for k, v in cond.items())


class SemanticStateMachine:
    """Algorithm 1, fed one sample at a time (`step`); the offline run feeds only the samples where the
    flags change, which gives the same result because no skill can start and end on the same flags."""

    def __init__(self, contact_ends_on_gripper: bool = True) -> None:
        self.skills = skill_table(contact_ends_on_gripper)
        self.start: dict[str, int | None] = {s.name: None for s in self.skills}
        self._last: tuple[bool, ...] | None = None

    def active(self) -> list[tuple[str, int]]:
        """(name, start) of the skills now ACTIVE."""
        return [(s.name, st) for s in self.skills if (st := self.start[s.name]) is not None]

    def _activate(self, i: int, flags: Mapping[str, bool]) -> None:
        for s in self.skills:
            if self.start[s.name] is None and _holds(s.pre, flags) and _holds(s.overall, flags):
                self.start[s.name] = i

    def step(self, i: int, flags: tuple[bool, bool, bool, bool]) -> Segment | None:
        """Sample `i` with flags (open, holding, moving, contact); returns the skill that is DONE, if any."""
        if flags == self._last:
            return None
        self._last = flags
        named = dict(zip(FLAG_NAMES, flags, strict=True))
        for s in self.skills:
            start = self.start[s.name]
            if start is None:
                if _holds(s.pre, named) and _holds(s.overall, named):
                    self.start[s.name] = i
                continue
            if any(_holds(p, named) for p in s.post):
                for k in self.start:
                    self.start[k] = None
                self._activate(i, named)
                return Segment(start, i, s.name)
            if not _holds(s.overall, named):
                self.start[s.name] = None
        return None

    def finish(self, n: int) -> Segment | None:
        """At the end of a recording of `n` samples: the ACTIVE Move or Contact skill closed at `n` (a gripper
        skill that never met its postconditions is not one)."""
        open_ = [(st, name) for name, st in self.active() if st < n and name in (MOVE, CONTACT)]
        if not open_:
            return None
        st, name = min(open_)
        return Segment(st, n, name)


def run_state_machine(flags: Flags, contact_ends_on_gripper: bool = True, offset: int = 0,
                      machine: SemanticStateMachine | None = None) -> list[Segment]:
    """The DONE segments of consecutive flagged samples (indices from `offset`), in time order."""
    m = machine or SemanticStateMachine(contact_ends_on_gripper)
    stacked = np.stack(flags, axis=1)
    change = np.ones(len(stacked), bool)
    change[1:] = np.any(stacked[1:] != stacked[:-1], axis=1)
    out = []
    for i in np.flatnonzero(change):
        seg = m.step(offset + int(i), tuple(bool(x) for x in stacked[i]))
        if seg is not None:
            out.append(seg)
    return out


def semantic_segments(flags: Flags, contact_ends_on_gripper: bool = True) -> list[Segment]:
    """Algorithm 1 over a whole recording, the skill still active at the end closed there."""
    m = SemanticStateMachine(contact_ends_on_gripper)
    out = run_state_machine(flags, machine=m)
    last = m.finish(len(flags.open))
    if last is not None:
        out.append(last)
    return out


def fill_gaps(segments: list[Segment], n: int, label: str = MOVE) -> list[Segment]:
    """Tile [0, n): the parts no skill claimed (a dropped skill) get `label`."""
    out: list[Segment] = []
    pos = 0
    for s in segments:
        if s.start > pos:
            out.append(Segment(pos, s.start, label))
        out.append(s)
        pos = s.end
    if pos < n:
        out.append(Segment(pos, n, label))
    return out
