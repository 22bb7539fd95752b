"""The robot's time lines (`shared.clock`): one outlier costs only itself, a restart moves every stream, nothing
held is lost. Tables for the faults measured on a live cell, properties (hypothesis) for the rest."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import keys
from shared.clock import AHEAD, BEHIND, ROBOT_STREAMS, ClockSettings, Outcome, SampleClock

FT, POSE, GRIP = ROBOT_STREAMS
DT = 0.002  # 500 Hz


class Taken:
    """What a consumer of the clock sees: the samples delivered, rejected, and where the restarts fell."""

    def __init__(self, clock: SampleClock[Any] | None = None) -> None:
        self.clock = clock or SampleClock()
        self.delivered: list[tuple[str, float]] = []
        self.rejected: list[tuple[str, float, str]] = []
        self.restarts: list[int] = []  # len(delivered) at each restart
        self.jumps: list[tuple[str, float, float]] = []

    def take(self, out: Outcome[Any]) -> None:
        self.rejected += [(r.key, r.t, r.reason) for r in out.rejected]
        if out.restarted:
            self.restarts.append(len(self.delivered))
        self.jumps += out.jumps
        self.delivered += [(k, t) for k, t in out.accepted]

    def offer(self, key: str, t: float) -> None:
        self.take(self.clock.offer(key, t, t))

    def stream(self, times: list[float], streams: tuple[str, ...] = ROBOT_STREAMS) -> None:
        for t in times:
            for k in streams:
                self.offer(k, t)


def ticks(t0: float, n: int) -> list[float]:
    return [t0 + i * DT for i in range(n)]


@pytest.mark.parametrize(("fault", "reason"), [(lambda t: t - 5.0, BEHIND), (lambda t: t + 1000.0, AHEAD),
                                               (lambda t: 1e9, AHEAD), (lambda t: t, BEHIND),
                                               (lambda t: t - 0.5 * DT, BEHIND)])
def test_one_outlier_on_robot_ft_costs_only_itself(fault, reason):
    """The faults injected into a live demonstration (issue 19): 5 s in the past, 1000 s ahead, t = 1e9; and a
    duplicate time, and one a little out of order."""
    seen = Taken()
    seen.stream(ticks(100.0, 500))
    t_fault = seen.clock.now
    seen.offer(FT, fault(t_fault))
    seen.stream(ticks(t_fault + DT, 500))
    assert seen.rejected == [(FT, fault(t_fault), reason)]
    assert seen.restarts == [] and seen.jumps == []
    for k in ROBOT_STREAMS:
        assert [t for key, t in seen.delivered if key == k] == ticks(100.0, 500) + ticks(t_fault + DT, 500)


def test_a_sample_a_little_ahead_is_taken_and_the_stream_until_it_passes_it_rejected():
    seen = Taken()
    seen.stream(ticks(100.0, 100))
    t_fault = seen.clock.now + 0.03
    seen.offer(FT, t_fault)
    seen.stream(ticks(100.0 + 100 * DT, 100))
    assert [t for k, t, _ in seen.rejected] == [t for t in ticks(100.0 + 100 * DT, 100) if t <= t_fault]
    assert 14 <= len(seen.rejected) <= 15 and seen.restarts == [] and seen.jumps == []  # 0.03 s of them
    ft = [t for k, t in seen.delivered if k == FT]
    assert ft == sorted(ft)  # in time order: each stream is


def test_a_restart_moves_every_stream_and_keeps_the_held_samples():
    seen = Taken()
    seen.stream(ticks(500.0, 100))
    seen.stream(ticks(0.0, 100))  # the robot came back with its clock from zero
    assert seen.restarts == [300] and seen.rejected == []
    assert seen.delivered[:300] == [(k, t) for t in ticks(500.0, 100) for k in ROBOT_STREAMS]
    assert sorted(seen.delivered[300:], key=lambda x: (x[1], ROBOT_STREAMS.index(x[0]))) == seen.delivered[300:]
    assert sorted(seen.delivered[300:]) == sorted((k, t) for t in ticks(0.0, 100) for k in ROBOT_STREAMS)
    # the new line's events start afresh
    assert seen.clock.offer(keys.TEACH_STATE, 0.1, "s").accepted


def test_one_stream_going_back_for_long_while_the_others_go_on_is_not_a_restart():
    s = ClockSettings(max_held=50)
    seen = Taken(SampleClock(settings=s))
    seen.stream(ticks(500.0, 10))
    for t_old, t_new in zip(ticks(500.0 + 10 * DT, 120), ticks(0.0, 120), strict=True):
        seen.offer(FT, t_new)  # a second publisher on robot/ft with its own clock, the real one gone
        seen.offer(POSE, t_old)
        seen.offer(GRIP, t_old)
    assert seen.restarts == []
    assert [t for k, t, _ in seen.rejected] == ticks(0.0, 100)  # rejected in lots of max_held; 20 still held
    assert seen.clock.held() == 20


def test_a_restart_on_one_stream_while_the_others_are_silent_is_taken_after_max_held():
    seen = Taken(SampleClock(settings=ClockSettings(max_held=50)))
    seen.stream(ticks(500.0, 10))
    seen.stream(ticks(0.0, 60), (FT,))  # a robot whose pose and gripper streams stopped with the restart
    assert seen.restarts == [30] and seen.rejected == []
    assert [t for k, t in seen.delivered[30:]] == ticks(0.0, 60)


def test_a_gap_in_one_stream_or_all_is_taken_without_a_restart():
    seen = Taken()
    seen.stream(ticks(10.0, 100))
    seen.stream(ticks(10.0 + 100 * DT, 200), (POSE, GRIP))
    seen.stream(ticks(10.0 + 300 * DT, 10))  # robot/ft lost 0.4 s on the way
    seen.stream(ticks(10.0 + 2000 * DT, 10))  # and every stream 3.4 s
    assert seen.restarts == [] and seen.rejected == []
    assert [j[0] for j in seen.jumps] == [FT, FT, POSE, GRIP]
    assert [t for k, t in seen.delivered if k == FT] == ticks(10.0, 100) + ticks(10.0 + 300 * DT, 10) + ticks(
        10.0 + 2000 * DT, 10)


def test_a_first_sample_far_off_gives_way_to_the_line_of_the_other_streams():
    seen = Taken()
    seen.offer(FT, 1e9)
    seen.stream(ticks(10.0, 20))
    assert seen.restarts == [] and seen.rejected == []
    assert seen.jumps == [(FT, 1e9, 10.0)]
    assert [t for k, t in seen.delivered if k == FT] == [1e9, *ticks(10.0, 20)]


def test_events_increase_and_stay_near_the_robot_clock():
    clock: SampleClock[str] = SampleClock()
    assert clock.offer(keys.TEACH_STATE, 5.0, "early").accepted  # before any robot sample: nothing to judge by
    for t in ticks(10.0, 10):
        clock.offer(FT, t, "ft")
    assert [r.reason for r in clock.offer(keys.TEACH_STATE, 4.0, "back").rejected] == [BEHIND]
    assert clock.offer(keys.TEACH_STATE, 5.0, "a change at the same time").accepted
    assert [r.reason for r in clock.offer(keys.TEACH_STATE, 1e9, "far").rejected] == [AHEAD]
    assert clock.offer(keys.TEACH_STATE, 10.01, "now").accepted == [(keys.TEACH_STATE, "now")]
    assert clock.offer(keys.EXECUTOR_STATUS, 10.0, "own key").accepted
    assert any(clock.offer(k, t, "back to zero").restarted for t in ticks(0.0, 5) for k in ROBOT_STREAMS[:1])
    assert clock.offer(keys.TEACH_STATE, 0.005, "after a restart").accepted


def test_unusable_settings_are_refused():
    with pytest.raises(ValueError, match="clock settings"):
        ClockSettings(confirm=10, max_held=5)


# ---- properties -----------------------------------------------------------------------------------------
steps = st.floats(0.0005, 0.049)


@st.composite
def interleaved(draw: st.DrawFn, lines: list[list[float]]) -> list[tuple[str, float]]:
    """The streams' samples on the given time lines (the same times for each stream), each stream in order,
    interleaved as Zenoh may deliver them (it keeps the order within a key only), after one sample of each (the
    clock judges a restart by the streams it has seen)."""
    pending = {k: [t for line in lines for t in line] for k in ROBOT_STREAMS}
    out = [(k, pending[k].pop(0)) for k in ROBOT_STREAMS]
    while any(pending.values()):
        k = draw(st.sampled_from([k for k, v in pending.items() if v]))
        out.append((k, pending[k].pop(0)))
    return out


@st.composite
def line(draw: st.DrawFn, t0: float, n: int) -> list[float]:
    t, out = t0, []
    for _ in range(n):
        out.append(t)
        t += draw(steps)
    return out


@settings(max_examples=100, deadline=None)
@given(data=st.data(), n=st.integers(2, 60), where=st.floats(0, 1), fault=st.one_of(
    st.floats(-1e4, -1e-6), st.floats(ClockSettings().max_step_s + 1e-6, 1e9), st.just(0.0)))
def test_property_one_outlier_anywhere_is_the_only_sample_rejected(data, n, where, fault):
    times = data.draw(line(100.0, n))
    i = min(int(where * n), n - 2)
    outlier = times[i] + fault
    seen = Taken()
    for t in times[:i + 1]:
        seen.offer(FT, t)
    seen.offer(FT, outlier)
    for t in times[i + 1:]:
        seen.offer(FT, t)
    assert seen.rejected == [(FT, outlier, BEHIND if outlier <= times[i] else AHEAD)]
    assert [t for _, t in seen.delivered] == times and seen.restarts == []


@pytest.mark.slow
@settings(max_examples=100, deadline=None)
@given(data=st.data(), n_old=st.integers(1, 20), n_new=st.integers(5, 20),
       t_new=st.one_of(st.floats(0.0, 95.0), st.floats(115.0, 1e6)))
def test_property_a_restart_loses_nothing_and_comes_between_the_lines(data, n_old, n_new, t_new):
    old, new = data.draw(line(100.0, n_old)), data.draw(line(t_new, n_new))
    order = data.draw(interleaved([old, new]))
    seen = Taken()
    for k, t in order:
        seen.offer(k, t)
    assert seen.rejected == [] and len(seen.restarts) == 1
    cut = seen.restarts[0]
    for k in ROBOT_STREAMS:  # every sample once, each stream in order, the old line before the restart
        assert [t for key, t in seen.delivered[:cut] if key == k] == old
        assert [t for key, t in seen.delivered[cut:] if key == k] == new
