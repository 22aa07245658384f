"""Garbage collection during a flight: kept short, and measured.

CPython's cyclic collector stops the whole process while it runs; a full (generation 2)
collection scans every tracked object. In a long flight that pause grows with what the
process holds, and a pause is a gap in the control loop and in telemetry handling. Before
the flight, everything made while starting up (modules, the profile, the controller, the
link) is collected once and frozen (``gc.freeze``: moved to a permanent generation that
no collection scans), so a collection in flight scans only what the flight itself made.
Each collection's pause is timed (``gc.callbacks``) and reported in the flight summary:
``gc_collections``, ``gc_full_collections``, ``gc_pause_max_ms``.

The watchdog does not take such a pause for stale telemetry (the socket is read before it
judges: :meth:`offboard.mavlink.transport.Link.drain`); a pause longer than the
autopilot's own setpoint timeout would still end the flight, on the autopilot's side.
"""

from __future__ import annotations

import gc
import time


class GcWatch:
    """Freeze what start-up made, then time every collection until :meth:`stop`."""

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock = clock
        self.collections = 0
        self.full_collections = 0
        self.max_pause_s = 0.0
        self._t0: float | None = None
        self._on = False

    def start(self) -> None:
        gc.collect()
        gc.freeze()
        if not self._on:
            gc.callbacks.append(self._callback)
            self._on = True

    def stop(self) -> None:
        if self._on:
            gc.callbacks.remove(self._callback)
            self._on = False

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = self.clock()
            return
        if self._t0 is None:
            return
        pause = self.clock() - self._t0
        self._t0 = None
        self.collections += 1
        if info.get("generation") == 2:
            self.full_collections += 1
        self.max_pause_s = max(self.max_pause_s, pause)

    def summary(self) -> dict:
        return {"gc_collections": self.collections,
                "gc_full_collections": self.full_collections,
                "gc_pause_max_ms": round(self.max_pause_s * 1e3, 3)}
