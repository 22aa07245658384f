"""The flight's garbage-collection watch (offboard/companion/gcwatch.py)."""

from __future__ import annotations

import gc

from offboard.companion.app import fly
from offboard.companion.gcwatch import GcWatch
from tests.plant_process import Plant, _run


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


def test_a_flight_summary_reports_its_collections(tmp_path):
    plant = Plant("px4", tmp_path)
    try:
        s = _run(fly(plant.args(), log=plant.log))
    finally:
        plant.stop()
    assert s["result"] == "done", s
    print(f"collections {s['gc_collections']} (full {s['gc_full_collections']}), "
          f"longest {s['gc_pause_max_ms']:.1f} ms")
    assert s["gc_collections"] > 0
    assert 0.0 < s["gc_pause_max_ms"] < 1000.0
