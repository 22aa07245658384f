"""`offboard fly --pilot-engaged` on the bundled plant (both flavours), over real UDP on
127.0.0.1: the pilot (a pymavlink ground station on the plant's port in its own process,
``tests/pilot_gcs.py``, as a pilot's RC switch or QGC would) arms, takes off and
switches; the companion never arms, takes off or lands (offboard.companion.engage)."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.app import fly
from offboard.companion.engage import LANDED_STATE_WAIT_S, PilotEngaged
from offboard.companion.phases import Phase
from offboard.companion.vehicle import AutopilotStatus
from offboard.mavlink.dialect import Flavor, Mode
from tests.plant_process import Plant, _run, _when, assert_done

ROOT = Path(__file__).resolve().parents[1]

CIRCLE = """
[profile]
name = "pilot_circle"
description = "a slow circle, 2.5 m up, for the pilot-engaged tests"
[trajectory]
type = "circle"
center_m = [0.0, 0.0, -2.5]
radius_m = 3.0
speed_m_s = 3.0
ramp_s = 1.5
cruise_s = 4.0
start_angle_deg = 0.0
direction = "ccw"
yaw_deg = 0.0
settle_s = 0.5
[airframe]
mass_kg = 1.2
[sensors]
outlier_probability = 0.0
"""
TAKEOFF_M = 4.0  # the pilot's take-off height: the circle is 2.5 m up, 3 m to the north


@pytest.fixture(params=["px4", "ardupilot"])
def plant(request, tmp_path):
    p = Plant(request.param, tmp_path)
    p.profile.write_text(CIRCLE)
    yield p
    p.stop()


class _Pilot:
    """The pilot's ground station (``tests/pilot_gcs.py``) in its own process, one for the
    whole test: one address on the plant's port, as a pilot's QGC has."""

    def __init__(self, plant: Plant) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.pilot_gcs", str(plant.plant_port), plant.flavor],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=ROOT)

    def do(self, action: str) -> dict:
        """``action`` done: the mode and height after it; fails saying what was refused."""
        self.proc.stdin.write(action + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, f"the pilot's ground station exited: {self.proc.stderr.read()[-2000:]}"
        out = json.loads(line)
        assert "error" not in out, (action, out["error"])
        return out

    async def does(self, action: str) -> dict:
        return await asyncio.wait_for(asyncio.to_thread(self.do, action), 60.0)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.do("mode:land")
        self.proc.stdin.close()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def pilot(plant):
    p = _Pilot(plant)
    yield p
    p.close()


def _track_rows(trace: str) -> list[dict]:
    with open(trace) as f:
        return [r for r in csv.DictReader(f) if r["phase"] == "track"]


def test_the_pilot_engages_takes_over_and_resumes(plant, pilot):
    # GIVEN the companion started with --pilot-engaged on a slow circle, the vehicle on the
    #       ground: it waits in ENGAGE, armed nothing
    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        # WHEN the pilot takes off and holds 4 m up, then switches to OFFBOARD / GUIDED
        await pilot.does(f"takeoff:{TAKEOFF_M}")
        await asyncio.sleep(0.5)
        await pilot.does("mode:offboard")
        await _when(plant, "phase track", task=task)
        # ... switches to Hold / LOITER 1.5 s into the track, back after 1.5 s
        await asyncio.sleep(1.5)
        await pilot.does("mode:hold")
        await _when(plant, "the pilot has it", task=task, timeout_s=5.0)
        await asyncio.sleep(1.5)
        await pilot.does("mode:offboard")
        return await task

    s = _run(scenario(), timeout_s=120.0)
    # THEN the flight went ENGAGE, TRANSFER, TRACK, back to ENGAGE at the switch away,
    #      TRANSFER and TRACK again from where the track was left, the final hover and
    #      DONE in the autopilot's hold, the vehicle still in the air
    phases = [p for _, p, _ in s["transitions"]]
    print(f"\n{plant.flavor}: rmse {s['rmse_m']}; e2e {s['e2e_latency_us']}; " + "; ".join(
        f"{t:.1f} {p}: {w}" for t, p, w in s["transitions"]))
    assert_done(s)
    assert phases == ["checks", "engage", "transfer", "track", "engage", "transfer",
                      "track", "hover", "done"], s["transitions"]
    state = pilot.do("state")
    assert state["mode"] in ("AUTO.LOITER", "LOITER") and state["altitude_m"] > 1.0
    # ... the companion sent no arm, take-off or land: it found the vehicle armed
    assert not plant.saw("disarmed") and not plant.saw("autopilot land commanded")
    # ... the track resumed where it was left: the yield logged at 1-3 s of the track
    #     (1.5 s after TRACK began, HEARTBEAT at 1 Hz), the second TRACK "from" it
    left = next(w for _, p, w in s["transitions"] if p == "engage" and "resumes" in w)
    resumed = [w for _, p, w in s["transitions"] if p == "track"][1]
    tau = float(resumed.split()[1])
    assert 1.0 <= tau <= 3.5 and f"{tau:.1f} s of the track" in left, (left, resumed)
    # ... and tracked it (on both TRACK legs) within 0.1 m per axis
    assert max(s["rmse_m"].values()) < 0.1, s["rmse_m"]
    rows = _track_rows(s["trace"])
    assert rows and all(math.isfinite(float(r["x_m"])) for r in rows)


def test_ctrl_c_while_waiting_for_the_pilot_commands_nothing(plant, pilot):
    # GIVEN the companion in ENGAGE while the pilot flies (took off, holding)
    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        await pilot.does(f"takeoff:{TAKEOFF_M}")
        # WHEN the operator stops the companion (Ctrl-C)
        os.kill(os.getpid(), signal.SIGINT)
        return await task

    s = _run(scenario(), timeout_s=60.0)
    # THEN it ends ABORTED, commanding nothing: the vehicle stays in the pilot's mode,
    #      in the air
    assert s["result"] == "aborted", s["transitions"]
    assert "nothing commanded" in s["transitions"][-1][2]
    state = pilot.do("state")
    assert state["mode"] in ("AUTO.LOITER", "LOITER")
    assert state["altitude_m"] > TAKEOFF_M - 1.0


def test_a_switch_on_the_ground_is_not_taken(plant, pilot):
    # GIVEN the companion in ENGAGE, the vehicle on the ground, disarmed
    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        # WHEN the pilot switches to OFFBOARD / GUIDED there
        if plant.flavor == "px4":  # PX4 takes OFFBOARD disarmed once the stream is live
            await asyncio.sleep(1.0)
        await pilot.does("mode:offboard")
        await _when(plant, "engages in the air only", task=task, timeout_s=5.0)
        os.kill(os.getpid(), signal.SIGINT)
        return await task

    s = _run(scenario(), timeout_s=60.0)
    # THEN the companion says so and does not engage (no transfer), nothing armed
    phases = [p for _, p, _ in s["transitions"]]
    assert "transfer" not in phases and s["result"] == "aborted", s["transitions"]
    assert pilot.do("state")["altitude_m"] < 0.5


class _Intake:
    def state(self):
        return None

    def age_s(self, _now: float) -> float:
        return 0.0  # fresh telemetry


class _Waiting(PilotEngaged):
    """Only what ENGAGE's wait reads: the autopilot's status, a clock, a log."""

    def __init__(self, status: AutopilotStatus) -> None:
        self.session = types.SimpleNamespace(status=status, intake=_Intake())
        self.phase = Phase.ENGAGE
        self._land_requested = False
        self.opt = types.SimpleNamespace(stale_s=0.1)
        self.lines: list[str] = []
        self.said = asyncio.Event()
        self.clock = time.monotonic

    def log(self, line: str) -> None:
        self.lines.append(line)
        self.said.set()


def test_a_switch_is_judged_on_the_landed_state_sent_after_it():
    # GIVEN ArduPilot in BRAKE after the pilot's GUIDED take-off, the last landed state
    #       the companion has still TAKEOFF (EXTENDED_SYS_STATE comes at 5 Hz)
    st = AutopilotStatus(flavor=Flavor.ARDUPILOT, mode=None, armed=True,
                         landed_state=mavlink.MAV_LANDED_STATE_TAKEOFF,
                         landed_state_s=time.monotonic())
    waiting = _Waiting(st)

    async def scenario():
        task = asyncio.create_task(waiting._await_pilot())
        await asyncio.sleep(0.05)
        # WHEN the pilot switches to GUIDED, and IN_AIR arrives 0.2 s later
        st.mode = Mode.OFFBOARD
        await asyncio.sleep(0.2)
        st.landed_state, st.landed_state_s = mavlink.MAV_LANDED_STATE_IN_AIR, time.monotonic()
        return await asyncio.wait_for(task, 2.0)

    # THEN the flight engages, judged on IN_AIR, saying nothing about the ground
    assert asyncio.run(scenario()) is True
    assert not any("on the ground" in line for line in waiting.lines), waiting.lines


def test_a_switch_with_no_newer_landed_state_is_judged_on_the_last_after_the_wait():
    # GIVEN ArduPilot on the ground, disarmed, in LOITER; WHEN the pilot switches to GUIDED
    #       and no landed state comes after it
    st = AutopilotStatus(flavor=Flavor.ARDUPILOT, mode=None, armed=False,
                         landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND,
                         landed_state_s=time.monotonic())
    waiting = _Waiting(st)

    async def scenario():
        task = asyncio.create_task(waiting._await_pilot())
        await asyncio.sleep(0.05)
        st.mode = Mode.OFFBOARD
        switched = time.monotonic()
        await asyncio.wait_for(waiting.said.wait(), 2.0)
        said_after = time.monotonic() - switched
        waiting.phase = Phase.ABORTED
        return said_after, await asyncio.wait_for(task, 2.0)

    # THEN after LANDED_STATE_WAIT_S it says the switch on the ground is not taken
    said_after, engaged = asyncio.run(scenario())
    assert engaged is False
    assert "GUIDED on the ground" in waiting.lines[0]
    assert said_after >= LANDED_STATE_WAIT_S - 0.02
