"""The flight's garbage-collection watch (offboard/companion/gcwatch.py) and tick
statistics (offboard/companion/flight.py, LoopStats); a flight's summary carries both
(tests/test_offboard_flight.py, test_full_flight)."""

from __future__ import annotations

import gc

from offboard.companion.flight import LoopStats
from offboard.companion.gcwatch import GcWatch


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.004  # each reading 4 ms after the last: a collection "takes" 4 ms
        return self.t


def test_every_collection_is_timed_and_full_ones_counted():
    w = GcWatch(clock=Clock())
    w.start()
    try:
        assert gc.get_freeze_count() > 0  # what start-up made is frozen
        gc.collect(0)
        gc.collect(2)
    finally:
        w.stop()
    gc.collect(2)  # after stop: not counted
    s = w.summary()
    assert s["gc_collections"] >= 2
    assert s["gc_full_collections"] >= 1
    assert s["gc_pause_max_ms"] == 4.0


def test_tick_intervals_and_late_ticks_from_the_send_times():
    # 250 Hz with one tick 12 ms late and one of 9 ms: intervals 4, 4, 12, 4, 9 ms
    st = LoopStats(send_times_s=[0.0, 0.004, 0.008, 0.020, 0.024, 0.033])
    s = st.summary(period_s=0.004)
    assert s["late_ticks"] == 2  # 12 and 9 ms > 8 ms
    assert abs(s["tick_interval_ms"]["max"] - 12.0) < 1e-9
    assert abs(s["tick_interval_ms"]["p50"] - 4.0) < 1e-9
    assert "tick_interval_ms" not in st.summary()  # no period: no tick figures
