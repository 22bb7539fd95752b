"""The live sim's clock: after a stall it steps at most a few ticks' worth, then keeps real time again."""

from __future__ import annotations

import pytest

from services.sensor_sim.service import MAX_CATCH_UP_S, SimService
from shared.session import SessionSettings


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_a_stall_is_forgotten_not_caught_up(speed):
    svc = SimService(SessionSettings(mode="client", connect=["tcp/127.0.0.1:1"], namespace="x"), speed=speed)
    svc._wall0, svc._sim0 = 100.0, 5.0
    most = max(MAX_CATCH_UP_S, 2.5 * svc.tick_period * speed)
    assert svc.sim_time_due(100.01, 5.0) == pytest.approx(0.01 * speed)  # on time: one tick's worth
    t = 5.0 + 0.01 * speed
    due = svc.sim_time_due(101.01, t)  # a 1 s stall
    assert due == pytest.approx(most) and svc.counters["clock_jumps"] == 1
    t += due
    for k in range(1, 50):  # then real time again, one tick's worth per tick: no runaway
        due = svc.sim_time_due(101.01 + 0.01 * k, t)
        assert due == pytest.approx(0.01 * speed)
        t += due
    assert svc.counters["clock_jumps"] == 1
