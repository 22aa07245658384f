"""Settings for the whole test session.

The flight tests run the companion inside the pytest process. Late in a full run that
process holds what every earlier test left, and a full (generation 2) garbage collection
then pauses it for 100-190 ms (measured with ``gc.callbacks`` over a whole ``make test``,
Dec 15: 15 pauses above 30 ms, the longest 187 ms). That is longer than the companion's
100 ms telemetry watchdog, so a flight could fail safe on a pause that a real companion
process, with its small heap, would not have. Before each test, what earlier tests left is
frozen (``gc.freeze``: moved to the permanent generation, never scanned again), so each
collection only scans what the test itself creates.
"""

from __future__ import annotations

import gc


def pytest_runtest_setup(item) -> None:
    gc.freeze()
