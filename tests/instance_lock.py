"""One SITL instance number per process on this machine, held for as long as it is used.

Choosing an instance by its ports being free now is a race: the ports are bound only once
the autopilot (and the companion, and the tests' ground station) start, so two suites
started close together (CI on a clean clone beside a developer's run) could both choose
the same ``N`` and then share its ports (a ground-station socket bound with SO_REUSEADDR
receives another suite's datagrams). An advisory ``flock`` on ``/tmp/aneso-<kind>-N.lock``
taken when ``N`` is chosen and kept while the object that chose it lives closes the race;
the kernel drops it when the process ends, however it ends.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable, Iterable
from typing import IO

LOCK_DIR = "/tmp"


def claim_instance(kind: str, candidates: Iterable[int],
                   ports_free: Callable[[int], bool]) -> tuple[int, IO[bytes]]:
    """The first of ``candidates`` whose lock this process could take and whose ports are
    free, and the open lock file that holds it (keep it: closing it releases ``N``)."""
    candidates = list(candidates)
    for n in candidates:
        f = open(os.path.join(LOCK_DIR, f"aneso-{kind}-{n}.lock"), "wb")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        if ports_free(n):
            return n, f
        f.close()
    raise RuntimeError(f"no free {kind} instance among {candidates}: each is "
                       f"locked by another process ({LOCK_DIR}/aneso-{kind}-N.lock) or its "
                       "ports are in use")
