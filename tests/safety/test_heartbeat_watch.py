"""The heartbeat watch of both robot drivers (drivers/robot/heartbeat.py) against an
independent model of the controller: a counter advancing every period P (at most a third of
the timeout T, the documented rule), frozen from t_f on (or never), read at arbitrary poll
times."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.drivers.robot.heartbeat import HeartbeatWatch

T = 0.8  # heartbeat_timeout_s


def _beat(t: float, period: float, phase: float, frozen_at: float) -> int:
    """The controller's HEARTBEAT at time t (the oracle)."""
    return int(math.floor((min(t, frozen_at) + phase) / period)) & 0xFFFF


gaps = st.lists(st.floats(0.001, 2.0), min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(gaps=gaps, period=st.floats(0.02, T / 3), phase=st.floats(0.0, 1.0),
       freeze=st.one_of(st.none(), st.floats(0.0, 20.0)))
def test_no_false_alarm_and_alive_means_alive(gaps: list[float], period: float, phase: float,
                                             freeze: float | None) -> None:
    frozen_at = math.inf if freeze is None else freeze
    watch = HeartbeatWatch()
    t = 0.0
    for gap in gaps:
        t += gap
        stayed = watch.seen(_beat(t, period, phase, frozen_at), t, T)
        if stayed is not None:
            # a frozen controller, never a live one (the value stayed longer than a period
            # since it was first possibly there, which is at least half a timeout back)
            assert freeze is not None, (t, stayed)
            assert frozen_at < t - T / 2 + period + 1e-9, (t, stayed, frozen_at)
            return
        if watch.alive(t, T):
            # proven alive within half a timeout: it had not frozen before t - T/2
            assert frozen_at >= t - T / 2 - 1e-9, (t, watch.alive_at, frozen_at)


@settings(max_examples=300, deadline=None)
@given(gaps=st.lists(st.floats(0.001, T / 2), min_size=5, max_size=200),
       period=st.floats(0.02, T / 3), phase=st.floats(0.0, 1.0), freeze=st.floats(0.0, 5.0))
def test_a_freeze_is_reported_within_the_timeout_and_one_poll(
        gaps: list[float], period: float, phase: float, freeze: float) -> None:
    """Polls at most T/2 apart: a freeze after the first poll is reported by the first poll
    later than freeze + T + the largest gap; one before it, a timeout after that first poll."""
    watch = HeartbeatWatch()
    t = 0.0
    first = gaps[0]
    for gap in gaps:
        t += gap
        stayed = watch.seen(_beat(t, period, phase, freeze), t, T)
        if stayed is not None:
            assert t <= max(freeze, first) + T + max(gaps) + 1e-9
            return
    assert t <= max(freeze, first) + T + max(gaps) + 1e-9  # the polls ended before the deadline
