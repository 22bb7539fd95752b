"""The semantic state machine (thesis algorithm 1) on hand-made flag sequences, one per row of table 3.2."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter.semantic import (
    ContactRule,
    Flags,
    Segment,
    compute_flags,
    contact_flag,
    contact_from_levels,
    fill_gaps,
    semantic_segments,
)
from shared.skills import CLOSE_GRIPPER, CONTACT, MOVE, OPEN_GRIPPER, PICK, PLACE


def _flags(*rows: str, repeat: int = 3) -> Flags:
    """Each row: four characters for open/holding/moving/contact ('1' set, '0' not), held `repeat` samples."""
    a = np.array([[c == "1" for c in r] for r in rows for _ in range(repeat)])
    return Flags(*a.T)


def _segments(*rows: str, strict: bool = False) -> list[Segment]:
    return semantic_segments(_flags(*rows), contact_ends_on_gripper=not strict)


# open, holding, moving, contact
OPEN_IDLE, CLOSED_IDLE, HOLDING = "1000", "0000", "0100"


@pytest.mark.parametrize(("rows", "skill"), [
    # pre: no object, open, moving; post: holding, closed, still
    ((OPEN_IDLE, "1010", "0010", HOLDING), PICK),
    # pre: holding, closed, moving; post: no object, open, still
    ((HOLDING, "0110", "1110", OPEN_IDLE), PLACE),
    ((OPEN_IDLE, "1010", "0010", CLOSED_IDLE), CLOSE_GRIPPER),  # post: no object, closed, still
    ((CLOSED_IDLE, "0010", "1010", OPEN_IDLE), OPEN_GRIPPER),  # pre: no object, closed, moving
])
def test_gripper_skills(rows: tuple[str, ...], skill: str) -> None:
    segs = _segments(*rows)
    assert [s.label for s in segs] == [MOVE, skill, MOVE]
    assert segs[1] == Segment(3, 9, skill)  # from the first moving sample to the first still one


def test_move_ends_on_contact_and_contact_on_release() -> None:
    segs = _segments(CLOSED_IDLE, "0001", "0001", CLOSED_IDLE)
    assert segs == [Segment(0, 3, MOVE), Segment(3, 9, CONTACT), Segment(9, 12, MOVE)]


def test_move_ends_when_the_gripper_starts_moving() -> None:
    segs = _segments(OPEN_IDLE, "1010", HOLDING)
    assert segs[0] == Segment(0, 3, MOVE) and segs[1].label == PICK


def test_contact_over_all_condition_fails_when_the_gripper_moves_strict_thesis() -> None:
    """Thesis reading: the contact skill is reset to IDLE (dropped) when the gripper moves during contact."""
    rows = (HOLDING, "0101", "0111", "1000")
    strict = _segments(*rows, strict=True)
    assert CONTACT not in [s.label for s in strict]
    assert [s.label for s in strict] == [MOVE, PLACE, MOVE]
    assert fill_gaps(strict, 12)[1] == Segment(3, 6, MOVE)  # the dropped part is filled
    ours = _segments(*rows)
    assert [s.label for s in ours] == [MOVE, CONTACT, PLACE, MOVE]


def test_no_skill_is_found_without_its_preconditions() -> None:
    """Closed fingers without an object that move and stop closed start Open Gripper (its preconditions)
    but never meet its postconditions (open): no gripper skill is found, Move resumes."""
    segs = _segments(CLOSED_IDLE, "0010", CLOSED_IDLE)
    assert [s.label for s in segs] == [MOVE, MOVE]
    assert segs[0].end == 3 and segs[1].start == 6


def test_flags_from_measurements() -> None:
    width = np.array([1.0, 1.0, 0.8, 0.5, 0.3, 0.3, 0.3])
    status = np.array([-1, -1, 0, 0, 0, 1, 1])
    wrench = np.zeros((7, 6))
    wrench[5, 2] = 5.5  # just over 5 N
    wrench[6, 3:] = [1.5, 1.5, 0]  # |tau| 2.12 Nm
    f = compute_flags(width, status, contact_flag(wrench))
    assert f.open.tolist() == [True, True, True, False, False, False, False]
    assert f.moving.tolist() == [False, False, True, True, True, False, False]
    assert f.holding.tolist() == [False] * 5 + [True, True]  # last value held while moving
    assert f.contact.tolist() == [False] * 5 + [True, True]
    # carried state: a piece that starts while moving keeps the holding flag of the piece before
    g = compute_flags(width[2:], status[2:], contact_flag(wrench[2:]), prev_holding=True)
    assert g.holding.tolist()[:3] == [True] * 3 and g.moving[0]


def test_contact_rule_hysteresis_and_onset() -> None:
    force = np.array([0, 1, 3, 4, 6, 4, 3, 6, 1.5, 0, 3, 3, 0, 2.5, 6])
    wrench = np.zeros((len(force), 6))
    wrench[:, 2] = force
    thesis = ContactRule.thesis()
    assert contact_from_levels(*thesis.levels(wrench), thesis.lookahead).tolist() == (force > 5).tolist()
    rule = ContactRule(lookahead=2)
    got = contact_from_levels(*rule.levels(wrench), rule.lookahead)
    # 3 N at index 2 is two samples before 6 N: onset; stays through 4, 3 N; released at 1.5 N;
    # the 3 N bump at 10-11 never reaches 5 N; at 13 the onset is one sample before 6 N
    expected = [0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 1, 1]
    assert got.astype(int).tolist() == expected
    # the same flags from a piece that starts at a run start (as the online segmenter computes them)
    np.testing.assert_array_equal(contact_from_levels(*rule.levels(wrench[9:]), 2), got[9:])
