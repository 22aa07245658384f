"""The MAVLink flight log that survives an abort: a ``.tlog`` of every packet.

``.tlog`` is the format QGroundControl, MAVProxy and pymavlink's ``mavlogdump.py`` read:
each record is an 8-byte big-endian timestamp (microseconds since the Unix epoch)
followed by the raw MAVLink packet as it crossed the link. It is flushed every ``flush_s``
and on close; ``close()`` also fsyncs, and callers close it in ``finally`` blocks, so a
crash or Ctrl-C loses at most ``flush_s`` of data.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path
from typing import IO

_TLOG_TS = struct.Struct(">Q")


class TlogWriter:
    """Append raw MAVLink packets with their wall-clock receive/send time."""

    def __init__(self, path: str | Path, flush_s: float = 0.5, exclusive: bool = False) -> None:
        """``exclusive``: a new file, FileExistsError if ``path`` exists (a flight's log
        never continues another's); else appended to."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] | None = open(self.path, "xb" if exclusive else "ab")
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.records = 0

    def write(self, packet: bytes, unix_time_s: float | None = None) -> None:
        if self._f is None:
            return
        t = time.time() if unix_time_s is None else unix_time_s
        self._f.write(_TLOG_TS.pack(int(t * 1e6)) + packet)
        self.records += 1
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
