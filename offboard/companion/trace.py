"""The controller trace of a flight: CSV with a header, one row per controller update.

Flushed every ``flush_s`` and on close; ``close()`` also fsyncs, and callers close it in
``finally`` blocks, so a crash or Ctrl-C loses at most ``flush_s`` of rows. The MAVLink
side of the log is ``offboard.mavlink.tlog``.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO


class TraceWriter:
    """CSV rows of named float columns, flushed periodically."""

    def __init__(self, path: str | Path, columns: Sequence[str], flush_s: float = 0.25) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] | None = open(self.path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(columns)
        self.columns = tuple(columns)
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.rows = 0

    def write(self, row: Sequence[float | str]) -> None:
        if self._f is None:
            return
        if len(row) != len(self.columns):
            raise ValueError(f"trace row has {len(row)} values for {len(self.columns)} columns")
        self._w.writerow(row)
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self._f.flush()
            self._last_flush = now

    def close(self) -> None:
        if self._f is None:
            return
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None
