"""The bundled plant as a separate process on loopback, shared by the end-to-end tests."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import subprocess
import sys
import time

from offboard.companion.app import FlyArgs, free_udp_port
from offboard.companion.flight import unexpected_steps

PROFILE = """
[profile]
name = "short_hover"
description = "3 s hover 2.5 m up for end-to-end tests (low: every landing is short)"
[trajectory]
type = "hover"
position_m = [0.0, 0.0, -2.5]
duration_s = 3.0
[airframe]
mass_kg = 1.2
[wind]
mean_m_s = [1.0, 0.0, 0.0]
[sensors]
outlier_probability = 0.0
"""


PLANT_LATE_LIMIT_S = 0.1
"""The late-tick limit of flights on the plant whose subject is not timing: the plant and
the companion share this machine's two cores with the suite's other worker (and the host
takes 10-40 % of them: steal time measured), and there the companion's median latency
reached 20-80 ms, its worst 0.5 s, for seconds, while the plant, starved alike, flew on.
The guard itself, at the inner loop's own limits, is tested by
``test_a_computer_too_slow_to_fly_ends_in_the_autopilots_hold``; on real SITL the flights
keep those limits."""


PLANT_LOCKSTEP_S = 0.015
"""The plant's ``--lockstep`` in flights whose subject is not timing: simulated time runs
at most 15 ms past the companion's last setpoint (its ticks come every 4-8 ms: 250 Hz asked,
LOCAL_POSITION_NED's 125 Hz on the PX4 flavour), so the delay its setpoints see stays
under the 30 ms the inner loop flies with (``offboard.companion.tick.LATE_LIMIT_S``)
however busy the two cores are (a run with the suite's other worker beside it flew the
1 g drag test at 0.24 m RMSE in z against 0.03 idle). Tests about timing (watchdogs,
late ticks, rates, pauses) pass ``lockstep=False``."""


EKF_DELAY = ("--ekf-delay-s", "2")
"""ArduPilot's EKF start-up, compressed from the measured 41.7 s: the companion's wait for
the estimator runs in every ArduPilot end-to-end test."""


FAST_LANDING_PARAMS = {
    "px4": {"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 1.0},
    "ardupilot": {"LAND_SPEED": 150.0},
}
FAST_LANDING = {flavor: tuple(a for name, value in params.items()
                              for a in ("--param", f"{name}={value:g}"))
                for flavor, params in FAST_LANDING_PARAMS.items()}
"""Test convenience, not flight behaviour under test: the autopilot's LAND comes down at
1.5 m/s, not 0.7 / 0.5 m/s (PX4 disarms 1 s after touch-down, not 2 s), so each landing
from 2.5 m takes about 3 s, not 6 s (tests/test_px4_sitl.py does likewise on real PX4)."""


SITL_TELEMETRY_TIMEOUT_S = 0.25
"""The companion's watchdog (``--telemetry-timeout-s``) in flights on real PX4 and ArduCopter
SITL; the default 0.1 s stays for the bundled plant and the vehicle. Both SITLs run a
lockstep clock that stops when the host does not schedule them: in the tlogs of about 60
PX4 SITL flights (make test-px4, Dec 2026) the position stream's worst arrival gap while
the companion streamed was 30-60 ms in most, 66-95 ms in six and 135 ms once (CI,
test_ground_station_through_px4_pauses_continues_and_lands: the companion failed safe),
PX4's own clock advancing 8 ms meanwhile (its vehicle stood still); ArduCopter SITL, 15
flights, worst 75 ms, its clock 5 ms. 0.25 s is 1.85 x the worst, below the 0.3 s
setpoint timeout --configure gives both autopilots."""


LOCKSTEP_TELEMETRY_TIMEOUT_S = SITL_TELEMETRY_TIMEOUT_S
"""The watchdog in flights on the lockstep plant (``Plant``'s default): its clock stops when
the host does not schedule it, as the SITLs' do. A fresh-clone make test beside two CPU
hogs (Dec 21, 4d797d8) failed test_without_an_observer_the_assumed_drag_stands at 0.1 s:
in its tlog the plant (nice -10) sent nothing for 90 ms of wall time although the
companion's setpoint allowed it 15 ms more, then 3 samples at once; the companion, whose
ticks follow the telemetry, had nothing to answer. Flights about the watchdog run the plant
in real time (``lockstep=False``) at the default 0.1 s."""


def autopilot_priority() -> None:
    """``preexec_fn`` of an autopilot process (the plant, PX4 SITL, ArduCopter SITL): above
    the tests' own (nice -10) where allowed. It stands for the autopilot, which has a
    processor of its own; starved for 100 ms by the companion beside it, it stops its
    telemetry and the companion rightly fails safe (seen in fresh-clone runs: a plant with
    the suite on both cores, -n 2; PX4 SITL once in make test-px4, its lockstep clock
    stalled 130 ms in the ground-station pause test). Not permitted (not root): left as it
    is."""
    with contextlib.suppress(PermissionError, OSError):
        os.nice(-10)


class Plant:
    def __init__(self, flavor: str, tmp_path, extra: tuple[str, ...] = (),
                 lockstep: bool = True) -> None:
        self.flavor = flavor
        self.lockstep = lockstep
        self.plant_port, self.companion_port = free_udp_port(), free_udp_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_plant.cli", "--flavor", flavor, "--mavlink",
             f"udpin://127.0.0.1:{self.plant_port}", "--mavlink",
             f"udpout://127.0.0.1:{self.companion_port}",
             *(("--lockstep", f"{PLANT_LOCKSTEP_S:g}") if lockstep else ()),
             *(EKF_DELAY if flavor == "ardupilot" else ()), *FAST_LANDING[flavor], *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=autopilot_priority)
        try:
            time.sleep(0.5)
            assert self.proc.poll() is None, self.proc.stderr.read().decode()
            self.profile = tmp_path / "short_hover.toml"
            self.profile.write_text(PROFILE)
        except BaseException:  # (no stop() will come for a plant that was never returned)
            self.proc.kill()
            self.proc.wait()
            raise
        self.log_dir = tmp_path / "logs"
        self.lines: list[str] = []

    def args(self, **kw) -> FlyArgs:
        return FlyArgs(f"udpin://127.0.0.1:{self.companion_port}", str(self.profile),
                       log_dir=str(self.log_dir), configure=True,
                       **{"late_limit_s": PLANT_LATE_LIMIT_S,
                          **({"telemetry_timeout_s": LOCKSTEP_TELEMETRY_TIMEOUT_S}
                             if self.lockstep else {}), **kw})

    @property
    def url(self) -> str:
        """Where the companion listens (the plant sends its telemetry there)."""
        return f"udpin://127.0.0.1:{self.companion_port}"

    def log(self, line: str) -> None:
        self.lines.append(line)

    def saw(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    def status(self) -> str:
        """The plant process's state, for a failure message: running, or its exit code and
        the end of what it printed."""
        code = self.proc.poll()
        if code is None:
            return "the plant is running"
        return f"the plant exited with {code}: {self.proc.stderr.read().decode()[-1500:]}"

    def wait_mode(self, mode: str, timeout_s: float = 5.0) -> str | None:
        """The plant's mode (pymavlink's name, e.g. "LOITER") as a ground station on its
        port sees it in HEARTBEAT, waiting up to ``timeout_s`` for ``mode``."""
        from pymavlink import mavutil

        with mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.plant_port}",
                                        source_system=250) as gcs:
            deadline = time.monotonic() + timeout_s
            seen = None
            while time.monotonic() < deadline and seen != mode:
                gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                seen = hb and mavutil.mode_string_v10(hb)
            return seen

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def horizontal_rmse_m(rmse: dict) -> float:
    """RMS over both horizontal axes of a flight summary's per-axis RMSEs (m)."""
    return math.sqrt((rmse["x"] ** 2 + rmse["y"] ** 2) / 2.0)


ROUNDED_S = 0.001
"""A flight summary's transition times are rounded to 1 ms: an answer within that of the
press (the signal handler can run at once) is stamped before it."""
UNDER_WAY_S = 0.02
"""A step the sequence had already begun when Ctrl-C came lands within this of the press."""


async def press_ctrl_c(task: asyncio.Task) -> tuple[float, dict]:
    """The operator's Ctrl-C once (SIGINT to this process) now: when it was pressed
    (monotonic s) and the flight's summary."""
    os.kill(os.getpid(), signal.SIGINT)
    pressed = time.monotonic()
    return pressed, await task


def assert_done(s: dict, *context) -> None:
    """The flight ended ``done``; if not, the failure shows its error, its last three
    transitions and any ``context`` the test adds (log lines, the plant's output)."""
    assert s["result"] == "done", (s.get("error"), s.get("transitions", [])[-3:], *context)


def check_taken_over_and_resumed(s: dict, rmse_limit_m: float) -> None:
    """A pilot-engaged flight the pilot took over in the track (a switch away for 2 s,
    about 3 s into it) and handed back: ENGAGE, TRANSFER, TRACK, back to ENGAGE at the
    switch away, TRANSFER and TRACK again from where the track was left (3-5.5 s into it),
    the final hover and DONE, each horizontal axis within ``rmse_limit_m`` (m)."""
    phases = [p for _, p, _ in s["transitions"]]
    assert_done(s)
    assert phases == ["checks", "engage", "transfer", "track", "engage", "transfer",
                      "track", "hover", "done"], s["transitions"]
    resumed = [w for _, p, w in s["transitions"] if p == "track"][1]
    assert 3.0 <= float(resumed.split()[1]) <= 5.5, resumed
    assert max(s["rmse_m"][a] for a in "xy") < rmse_limit_m, s["rmse_m"]


def check_stopped_before_lift_off(s: dict, pressed: float, after_arm: bool) -> list[str]:
    """A Ctrl-C before lift-off: the flight ended ABORTED within 0.5 s of the press (just
    after the ARM command: 1.5 s, the arm's and the disarm's round trips), nothing took
    off, and nothing was armed unless the press came after ARM; pressed in the lift-off
    that can follow the arm at once (ArduPilot), the lift-off stopped and the autopilot
    landed. Returns the phases flown."""
    assert not unexpected_steps(s["transitions"]), s["transitions"]
    phases = [p for _, p, _ in s["transitions"]]
    after = [tr for tr in s["transitions"] if tr[0] >= pressed - ROUNDED_S]
    answer = next((tr for tr in after if tr[2].startswith("operator stop")), None)
    assert answer is not None, (s["result"], s.get("error"), s["transitions"], pressed)
    # a step already under way when the signal came may land first (asyncio runs the
    # signal's callback after the tasks that are ready in that loop pass: PX4's ARM ACK,
    # then OFFBOARD, stamped 0.3 ms after the press); nothing after that
    under_way = after[:after.index(answer)]
    assert len(under_way) <= 1 and all(t - pressed < UNDER_WAY_S for t, _, _ in under_way), \
        (under_way, pressed)
    assert answer[0] - pressed < (1.5 if after_arm else 0.5), answer[0] - pressed
    if after_arm and s["result"] == "done":
        assert phases[-3:] == ["takeoff", "land", "done"], s["transitions"]
        assert answer[2] == "operator stop during lift-off", answer
    else:
        assert s["result"] == "aborted", s["transitions"]
        assert answer[1] == "aborted", answer
        assert "takeoff" not in phases
    if not after_arm:
        assert "arm" not in phases
    assert s.get("params_restored", True), s.get("params_restore_errors")
    return phases


def _run(coro, timeout_s: float = 90.0):
    """Run a flight (or a scenario returning its summary); a summary whose transitions
    step outside the sequence's table fails here, whatever the test looks at."""
    result = asyncio.run(asyncio.wait_for(coro, timeout_s))
    if isinstance(result, dict) and "transitions" in result:
        assert not unexpected_steps(result["transitions"]), result["transitions"]
    return result


async def _when(plant: Plant, text: str, timeout_s: float = 40.0,
                task: asyncio.Task | None = None) -> None:
    """Until the flight's log has a line with ``text``; fails after ``timeout_s``, or as
    soon as ``task`` (the flight) has ended without it."""
    await when_logged(plant.lines, text, timeout_s, task, plant.status)


async def when_logged(lines: list[str], text: str, timeout_s: float = 40.0,
                      task: asyncio.Task | None = None, status=lambda: "") -> None:
    """Until ``lines`` (a flight's log) has one with ``text``; fails after ``timeout_s``,
    or as soon as ``task`` (the flight) has ended without it, with ``status()`` (what the
    simulator says) in the message."""
    deadline = time.monotonic() + timeout_s
    while not any(text in line for line in lines):
        if task is not None and task.done():
            raise AssertionError(f"the flight ended before {text!r}: "
                                 f"{task.exception() or task.result()}; {status()}")
        assert time.monotonic() < deadline, f"never saw {text!r}: {lines[-5:]}; {status()}"
        await asyncio.sleep(0.05)


