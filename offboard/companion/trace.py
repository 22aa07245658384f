"""The controller trace of a flight: CSV with a header, one row per controller update.

The control loop runs in the receive path, so :meth:`TraceWriter.write` only keeps the
row (a tuple append, well under a microsecond); the rows are formatted and written by
:meth:`TraceWriter.run`, a task that drains them every ``flush_s``, and by ``close()``,
which writes every row still pending and fsyncs. Callers close it in ``finally`` blocks,
so a Ctrl-C loses nothing and a crash of the process at most ``flush_s`` of rows. The
MAVLink side of the log is ``offboard.mavlink.tlog``.

``utc_of``: the name of a column on ``time.monotonic()`` (the trace's ``t_s``); a last
column ``utc_s`` (Unix time, s) is then added at each drain from the system clock's offset
to the monotonic one read at that drain, so it follows the clock when NTP sets it in
flight (a Raspberry Pi has no real-time clock: it starts from the last shutdown's time).
"""

from __future__ import annotations

import asyncio
import csv
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO


class TraceWriter:
    """CSV rows of named float columns, written off the caller's path."""

    def __init__(self, path: str | Path, columns: Sequence[str], flush_s: float = 0.25,
                 utc_of: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] | None = open(self.path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow((*columns, "utc_s") if utc_of is not None else columns)
        self.columns = tuple(columns)  # what write() takes
        self._utc_index = None if utc_of is None else self.columns.index(utc_of)
        self._flush_s = flush_s
        self._pending: list[Sequence[float | str]] = []
        self.rows = 0  # rows accepted by write()

    def write(self, row: Sequence[float | str]) -> None:
        """Keep one row (``len(columns)`` values) for the next drain."""
        if self._f is None:
            return
        if len(row) != len(self.columns):
            raise ValueError(f"trace row has {len(row)} values for {len(self.columns)} columns")
        self._pending.append(row)
        self.rows += 1

    def drain(self) -> int:
        """Format and write the pending rows, flush; returns how many were written."""
        if self._f is None or not self._pending:
            return 0
        rows, self._pending = self._pending, []
        i = self._utc_index
        if i is not None:
            offset_s = time.time() - time.monotonic()
            rows = [(*row, f"{row[i] + offset_s:.6f}") for row in rows]
        self._w.writerows(rows)
        self._f.flush()
        return len(rows)

    async def run(self) -> None:
        """Drain every ``flush_s`` until cancelled (``close()`` writes the rest)."""
        while self._f is not None:
            await asyncio.sleep(self._flush_s)
            self.drain()

    def close(self) -> None:
        if self._f is None:
            return
        self.drain()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None
