"""The real-PX4 suite's one rerun (tests/conftest.py): only a test under which PX4 SITL
itself broke (its simulated sensors silent, in PX4's own output) runs again, once."""

from __future__ import annotations

from pathlib import Path

pytest_plugins = ["pytester"]

CONFTEST = (Path(__file__).parent / "conftest.py").read_text()
INNER = '''
import pytest

RUNS = []


class FakeSitl:
    """Stands in for tests.px4_sitl.Px4Sitl's log: PX4's output is a list of lines."""
    def __init__(self):
        self.lines = []

    def log_size(self):
        return len(self.lines)

    def simulator_fault(self, since=0):
        return next((x for x in self.lines[since:] if "No valid data from" in x), None)


SITL = FakeSitl()
LOST = "WARN [health_and_arming_checks] Preflight Fail: No valid data from Baro 0"


@pytest.fixture(autouse=True)
def mark(request):
    request.node.px4_sitl = SITL
    request.node.px4_log_mark = SITL.log_size()


@pytest.mark.px4_sitl
@pytest.mark.parametrize("case", [CASE])
def test_flight(case):
    RUNS.append(case)
    attempt = len(RUNS)
    if case == "sensors lost once" and attempt == 1:
        SITL.lines.append(LOST)
        raise AssertionError("land: still armed 60 s after LAND")
    if case == "sensors lost twice":
        SITL.lines.append(LOST)
        raise AssertionError(f"attempt {attempt} failed")
    if case == "our own failure":
        raise AssertionError("telemetry stale")
    print(f"attempt {attempt} passed")
'''


def _run(pytester, case: str):
    pytester.makeconftest(CONFTEST)
    pytester.makeini("[pytest]\nmarkers =\n    px4_sitl: real PX4\n")
    pytester.makepyfile(INNER.replace("CASE", repr(case)))
    return pytester.runpytest_inprocess("-s", "-p", "no:cacheprovider")


def test_a_flight_under_which_px4_sitl_broke_runs_once_more_and_says_why(pytester):
    result = _run(pytester, "sensors lost once")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*PX4 SITL broke during the test (PX4: *No valid data from "
                                 "Baro 0*still armed 60 s after LAND*run again on a fresh PX4",
                                 "*attempt 2 passed*"])


def test_the_same_fault_twice_is_a_failure(pytester):
    result = _run(pytester, "sensors lost twice")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*attempt 2 failed*"])


def test_a_failure_of_ours_is_never_run_again(pytester):
    result = _run(pytester, "our own failure")
    result.assert_outcomes(failed=1)
    assert "run again" not in result.stdout.str()
