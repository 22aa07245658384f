"""`offboard fly --pilot-engaged` on the bundled plant (both flavours), over real UDP on
127.0.0.1: the pilot (a pymavlink ground station on the plant's port, as a pilot's RC
switch or QGC would) arms, takes off and switches; the companion never arms, takes off or
lands (offboard.companion.engage)."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import math
import os
import signal
import time

import pytest
from pymavlink import mavutil

from offboard.companion.app import fly
from offboard.mavlink.dialect import Flavor, Mode, set_mode_params
from tests.plant_process import Plant, _run, _when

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


class Pilot:
    """A ground station on the plant's own port: what a pilot's RC switch or QGC does."""

    def __init__(self, plant: Plant) -> None:
        self.flavor = plant.flavor
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{plant.plant_port}",
                                            source_system=255)
        deadline = time.monotonic() + 10.0
        while True:  # (the plant learns where we are from our HEARTBEAT, once it is up)
            self.m.mav.heartbeat_send(6, 8, 0, 0, 0)
            if self.m.wait_heartbeat(timeout=0.5) is not None:
                break
            assert time.monotonic() < deadline, "no HEARTBEAT from the plant"
        # its position at 10 Hz (ArduPilot streams only what a link asks for)
        assert self.command(511, 32, 100_000) == 0  # MAV_CMD_SET_MESSAGE_INTERVAL

    def close(self) -> None:
        self.m.close()

    def command(self, command: int, *params: float) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        for _ in range(5):
            self.m.mav.command_long_send(1, 1, command, 0, *p)
            ack = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            if ack is not None and ack.command == command:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def set_mode(self, mode: Mode) -> None:
        flavor = Flavor.PX4 if self.flavor == "px4" else Flavor.ARDUPILOT
        assert self.command(176, *set_mode_params(flavor, mode)) == 0, mode  # DO_SET_MODE

    def take_off(self) -> None:
        """Arm and take off to TAKEOFF_M, as a pilot would (ArduPilot: in GUIDED, as from a
        ground station; PX4: its Takeoff mode, which ends in Hold), then hold (LOITER)."""
        if self.flavor == "ardupilot":
            self.set_mode(Mode.OFFBOARD)  # GUIDED
        assert self.command(400, 1) == 0  # arm
        assert self.command(22, 0, 0, 0, math.nan, math.nan, math.nan, TAKEOFF_M) == 0
        deadline = time.monotonic() + 20.0
        while self.altitude_m() < TAKEOFF_M - 0.2:
            assert time.monotonic() < deadline, "the pilot's take-off did not climb"
        self.set_mode(Mode.HOLD)

    def _latest(self, kind: str, timeout_s: float = 2.0):
        """The next ``kind`` sent after what is queued now (the socket holds older ones)."""
        while self.m.recv_match(blocking=False) is not None:
            pass
        msg = self.m.recv_match(type=kind, blocking=True, timeout=timeout_s)
        assert msg is not None, f"no {kind} from the plant"
        return msg

    def altitude_m(self) -> float:
        return -self._latest("LOCAL_POSITION_NED").z

    def mode(self) -> str:
        return mavutil.mode_string_v10(self._latest("HEARTBEAT"))


def _track_rows(trace: str) -> list[dict]:
    with open(trace) as f:
        return [r for r in csv.DictReader(f) if r["phase"] == "track"]


def test_the_pilot_engages_takes_over_and_resumes(plant):
    # GIVEN the companion started with --pilot-engaged on a slow circle, the vehicle on the
    #       ground: it waits in ENGAGE, armed nothing
    pilot = Pilot(plant)

    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        # WHEN the pilot takes off and holds 4 m up, then switches to OFFBOARD / GUIDED
        await asyncio.to_thread(pilot.take_off)
        await asyncio.sleep(0.5)
        await asyncio.to_thread(pilot.set_mode, Mode.OFFBOARD)
        await _when(plant, "phase track", task=task)
        # ... switches to Hold / LOITER 1.5 s into the track, back after 1.5 s
        await asyncio.sleep(1.5)
        await asyncio.to_thread(pilot.set_mode, Mode.HOLD)
        await _when(plant, "the pilot has it", task=task, timeout_s=5.0)
        await asyncio.sleep(1.5)
        await asyncio.to_thread(pilot.set_mode, Mode.OFFBOARD)
        return await task

    try:
        s = _run(scenario(), timeout_s=120.0)
        # THEN the flight went ENGAGE, TRANSFER, TRACK, back to ENGAGE at the switch away,
        #      TRANSFER and TRACK again from where the track was left, the final hover and
        #      DONE in the autopilot's hold, the vehicle still in the air
        phases = [p for _, p, _ in s["transitions"]]
        print(f"\n{plant.flavor}: rmse {s['rmse_m']}; " + "; ".join(
            f"{t:.1f} {p}: {w}" for t, p, w in s["transitions"]))
        assert s["result"] == "done", s.get("error")
        assert phases == ["checks", "engage", "transfer", "track", "engage", "transfer",
                          "track", "hover", "done"], s["transitions"]
        assert pilot.mode() in ("AUTO.LOITER", "LOITER")
        assert pilot.altitude_m() > 1.0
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
    finally:
        with contextlib.suppress(Exception):
            pilot.set_mode(Mode.LAND)
        pilot.close()


def test_ctrl_c_while_waiting_for_the_pilot_commands_nothing(plant):
    # GIVEN the companion in ENGAGE while the pilot flies (took off, holding)
    pilot = Pilot(plant)

    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        await asyncio.to_thread(pilot.take_off)
        # WHEN the operator stops the companion (Ctrl-C)
        os.kill(os.getpid(), signal.SIGINT)
        return await task

    try:
        s = _run(scenario(), timeout_s=60.0)
        # THEN it ends ABORTED, commanding nothing: the vehicle stays in the pilot's mode,
        #      in the air
        assert s["result"] == "aborted", s["transitions"]
        assert "nothing commanded" in s["transitions"][-1][2]
        assert pilot.mode() in ("AUTO.LOITER", "LOITER")
        assert pilot.altitude_m() > TAKEOFF_M - 1.0
    finally:
        with contextlib.suppress(Exception):
            pilot.set_mode(Mode.LAND)
        pilot.close()


def test_a_switch_on_the_ground_is_not_taken(plant):
    # GIVEN the companion in ENGAGE, the vehicle on the ground, disarmed
    pilot = Pilot(plant)

    async def scenario():
        task = asyncio.create_task(fly(plant.args(pilot_engaged=True), log=plant.log))
        await _when(plant, "phase engage", task=task)
        # WHEN the pilot switches to OFFBOARD / GUIDED there
        if plant.flavor == "px4":  # PX4 takes OFFBOARD disarmed once the stream is live
            await asyncio.sleep(1.0)
        await asyncio.to_thread(pilot.set_mode, Mode.OFFBOARD)
        await _when(plant, "engages in the air only", task=task, timeout_s=5.0)
        os.kill(os.getpid(), signal.SIGINT)
        return await task

    try:
        s = _run(scenario(), timeout_s=60.0)
        # THEN the companion says so and does not engage (no transfer), nothing armed
        phases = [p for _, p, _ in s["transitions"]]
        assert "transfer" not in phases and s["result"] == "aborted", s["transitions"]
        assert pilot.altitude_m() < 0.5
    finally:
        pilot.close()
