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


def pytest_runtest_protocol(item, nextitem):
    """A real-PX4 test whose PX4 SITL broke under it (its simulated sensors fell silent:
    :meth:`tests.px4_sitl.Px4Sitl.simulator_fault`, PX4's own words) runs once more on a
    fresh PX4, saying so; any other failure, or the same fault twice, is the test's
    result. Tests name their PX4 with ``item.px4_sitl`` and ``item.px4_log_mark``."""
    if item.get_closest_marker("px4_sitl") is None:
        return None
    from _pytest.runner import runtestprotocol

    ihook = item.ihook
    ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    reports = runtestprotocol(item, nextitem=nextitem, log=False)
    sitl = getattr(item, "px4_sitl", None)
    fault = None
    if sitl is not None and any(r.failed for r in reports):
        fault = sitl.simulator_fault(item.px4_log_mark)
    if fault is not None:
        reporter = item.config.pluginmanager.get_plugin("terminalreporter")
        failed = next(r for r in reports if r.failed)
        crash = getattr(failed.longrepr, "reprcrash", None)
        why = crash.message if crash is not None else failed.longreprtext
        line = (f"\n{item.nodeid}: PX4 SITL broke during the test (PX4: {fault!r}); "
                f"its failure ({why.splitlines()[0][:300]!r}) is not counted: run again "
                "on a fresh PX4")
        if reporter is not None:
            reporter.write_line(line)
        item._initrequest()  # fresh fixture requests, as pytest-rerunfailures does
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
    for report in reports:
        ihook.pytest_runtest_logreport(report=report)
    ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True
