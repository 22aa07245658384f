"""End to end: a ground station commands the companion (pause/continue, land, return to
launch) and the operator checks a flight without arming, on the bundled plant over real
UDP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import random
import socket
import subprocess
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.cli import main as offboard_main
from offboard.companion.app import fly, free_udp_port
from offboard.mavlink import open_link
from tests.plant_process import PROFILE, Plant, _run, _when, assert_done

MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_PAUSE_CONTINUE = 193
MAV_CMD_DO_SET_MODE = 176
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3

# A 4 m circle at 4 m/s, 2.5 m up, its centre 4 m south of the launch point (the plant starts
# the vehicle at NED 0, 0, 0): the start is due north of the centre, over the launch point.
CIRCLE_PROFILE = PROFILE.replace('''[trajectory]
type = "hover"
position_m = [0.0, 0.0, -2.5]
duration_s = 3.0''', '''[trajectory]
type = "circle"
center_m = [-4.0, 0.0, -2.5]
radius_m = 4.0
speed_m_s = 4.0
ramp_s = 1.0
cruise_s = 14.0''')
RADIUS_M, CENTRE_XY_M, SPEED_M_S = 4.0, (-4.0, 0.0), 4.0
STOP_S = 35 / 16 * SPEED_M_S / 6.0
"""The pause's stop and the continue's ramp (35/16 x 4 m/s / 6 m/s^2: 1.46 s on the
vehicle's clock)."""
COMMAND_LAG_S = 0.3
"""How far (s) a command's ramp may sit from its send in the trace: the ground station's
datagram, the companion's loop, the last sample it flew, and the rows' mapped sample times
against this process's clock (measured on slow runs: 90 ms, 165 ms)."""


class GroundStation:
    """A ground station (system 255, component 190) on its own UDP socket."""

    def __init__(self, link, system_id: int = 255) -> None:
        self.link = link
        self.mav = mavlink.MAVLink(None, system_id, 190)
        self.system_id = system_id

    @classmethod
    async def open(cls, port: int, system_id: int = 255) -> GroundStation:
        return cls(await open_link(f"udpout://127.0.0.1:{port}", system_id=system_id,
                                   component_id=190), system_id)

    async def command(self, command: int, param1: float = 0.0, timeout_s: float = 3.0,
                      flight: asyncio.Task | None = None):
        """COMMAND_LONG to the companion (1/191); returns (ACK result, STATUSTEXTs).
        ``flight``: the companion's task, which must still be running (else its summary
        says why the command could not be answered)."""
        if flight is not None and flight.done():
            raise AssertionError(f"the flight ended before command {command}: "
                                 f"{flight.result().get('transitions')}")
        self.link.send(mavlink.MAVLink_command_long_message(1, 191, command, 0, param1,
                                                            0, 0, 0, 0, 0, 0))
        texts = []
        async with asyncio.timeout(timeout_s):
            while True:
                msg = (await self.link.recv()).msg
                if msg.get_type() == "STATUSTEXT":
                    texts.append(msg.text)
                elif msg.get_type() == "COMMAND_ACK" and msg.command == command:
                    return msg.result, texts

    def close(self) -> None:
        self.link.close()


def _rows(path) -> list[dict[str, float | str]]:
    with open(path) as f:
        return [{k: (v if k == "phase" else float(v)) for k, v in r.items()}
                for r in csv.DictReader(f)]


def test_ground_station_pauses_continues_and_returns_to_launch(tmp_path):
    # GIVEN the plant (PX4), a companion flying a 4 m circle at 4 m/s with a ground-station
    #       link, and a ground station on it
    plant = Plant("px4", tmp_path)
    plant.profile.write_text(CIRCLE_PROFILE)
    gcs_port = free_udp_port()
    answers: dict[str, tuple] = {}
    marks: dict[str, float] = {}

    async def scenario():
        task = asyncio.create_task(fly(plant.args(gcs_connect=f"udpin://127.0.0.1:{gcs_port}"),
                                       log=plant.log))
        gcs = await GroundStation.open(gcs_port)
        stranger = await GroundStation.open(gcs_port, system_id=42)
        try:
            await _when(plant, "phase prime")
            # WHEN it pauses before the vehicle flies a trajectory, commands something we
            #      do not serve, or a system that is not an allowed ground station pauses
            answers["early"] = await gcs.command(MAV_CMD_DO_PAUSE_CONTINUE, 0)
            answers["set_mode"] = await gcs.command(MAV_CMD_DO_SET_MODE, 1)
            answers["stranger"] = await stranger.command(MAV_CMD_DO_PAUSE_CONTINUE, 0)
            await _when(plant, "phase track")
            await asyncio.sleep(2.0)  # cruising at 4 m/s
            # WHEN it pauses in the track, holds 2.5 s, continues, and after 2 s returns to
            #      launch
            marks["pause"] = time.monotonic()
            answers["pause"] = await gcs.command(MAV_CMD_DO_PAUSE_CONTINUE, 0, flight=task)
            await asyncio.sleep(STOP_S + 2.5)  # the stop, then held
            marks["continue"] = time.monotonic()
            answers["continue"] = await gcs.command(MAV_CMD_DO_PAUSE_CONTINUE, 1, flight=task)
            await asyncio.sleep(2.0)
            answers["rtl"] = await gcs.command(MAV_CMD_NAV_RETURN_TO_LAUNCH, flight=task)
            return await task
        finally:
            gcs.close()
            stranger.close()

    try:
        s = _run(scenario(), 120.0)
    finally:
        plant.stop()
    # THEN each command is acknowledged with the right result and a STATUSTEXT saying why
    assert answers["early"][0] == TEMPORARILY_REJECTED, answers
    assert "not flying a trajectory" in " ".join(answers["early"][1])
    assert answers["set_mode"][0] == UNSUPPORTED, answers
    assert answers["stranger"][0] == DENIED and "system 42" in " ".join(answers["stranger"][1])
    for name in ("pause", "continue", "rtl"):
        assert answers[name][0] == ACCEPTED and answers[name][1], (name, answers[name])
    assert plant.saw("ground station 255: command 193: offboard: paused")
    # and the flight ends by landing at the launch point, after a return leg
    assert_done(s)
    assert any(w.startswith("return to launch") for _, _, w in s["transitions"]), s
    rows = _rows(s["trace"])
    last = rows[-1]
    assert math.hypot(last["x_m"], last["y_m"]) < 0.5, last
    # in the track the reference never jumps through the pause and continue: between two
    # rows it moves at most the path speed times the time between them on the vehicle's
    # clock (a loaded machine may miss ticks; the reference must never skip ahead of its
    # own speed) and stays on the circle
    track = [r for r in rows if r["phase"] == "track"]
    for a, b in zip(track, track[1:], strict=False):
        step = math.dist((a["ref_x_m"], a["ref_y_m"], a["ref_z_m"]),
                         (b["ref_x_m"], b["ref_y_m"], b["ref_z_m"]))
        dt = b["autopilot_t_s"] - a["autopilot_t_s"]  # the clock the reference runs on
        assert step < SPEED_M_S * dt + 1e-4, (a["t_s"], step)
    for r in track:
        assert math.hypot(r["ref_x_m"] - CENTRE_XY_M[0],
                          r["ref_y_m"] - CENTRE_XY_M[1]) == _approx(RADIUS_M)
    # paused: the reference stops within the 1.46 s stop of the command (both on the
    # vehicle's clock: the ramps run on it), stays still until the continue, and the
    # vehicle comes to rest by the end of it. A row's t_s is its sample's time mapped
    # from the vehicle's clock (never after the arrival, earlier when that clock slows, as
    # the lockstep plant's does on a busy machine) and a ramp starts from the last sample
    # flown: against the local time of a command, a row may sit up to COMMAND_LAG_S off
    stop = _from_first(track, marks["pause"], lambda r: _ref_speed(r) < 1e-6)
    assert stop, "the reference never stopped"
    assert stop[0]["autopilot_t_s"] - _vehicle_time_at(track, marks["pause"]) \
        < STOP_S + COMMAND_LAG_S, stop[0]
    moving = _from_first(stop, stop[0]["t_s"], lambda r: _ref_speed(r) >= 1e-6)
    assert moving and moving[0]["t_s"] > marks["continue"] - COMMAND_LAG_S, \
        (moving[:1], marks["continue"])
    held = stop[:len(stop) - len(moving)]
    assert len(held) > 200
    assert math.hypot(held[-1]["vx_m_s"], held[-1]["vy_m_s"]) < 0.3, held[-1]
    # continued: back to the circle's speed within the 1.46 s ramp
    after = _from_first(track, marks["continue"],
                        lambda r: _ref_speed(r) == _approx(SPEED_M_S))
    assert after, "the reference never came back to speed"
    assert after[0]["autopilot_t_s"] - _vehicle_time_at(track, marks["continue"]) \
        < STOP_S + COMMAND_LAG_S, after[0]


def _ref_speed(row: dict) -> float:
    return math.hypot(row["ref_vx_m_s"], row["ref_vy_m_s"])


def _from_first(rows: list[dict], local_s: float, holds) -> list[dict]:
    """``rows`` from the first one at or after local time ``local_s`` where ``holds``."""
    i = next((i for i, r in enumerate(rows) if r["t_s"] >= local_s and holds(r)), len(rows))
    return rows[i:]


def _vehicle_time_at(rows: list[dict], local_s: float) -> float:
    """The vehicle's clock (s) in the first row at or after local time ``local_s``."""
    return next(r["autopilot_t_s"] for r in rows if r["t_s"] >= local_s)


def _approx(x: float, rel: float = 1e-3):
    import pytest

    return pytest.approx(x, rel=rel)


def test_ground_station_land_brakes_where_the_vehicle_is_and_lands(tmp_path):
    # GIVEN a hover flight with a ground-station link
    plant = Plant("px4", tmp_path)
    gcs_port = free_udp_port()

    async def scenario():
        task = asyncio.create_task(fly(plant.args(gcs_connect=f"udpin://127.0.0.1:{gcs_port}"),
                                       log=plant.log))
        gcs = await GroundStation.open(gcs_port)
        try:
            await _when(plant, "phase track")
            # WHEN the ground station sends MAV_CMD_NAV_LAND to the companion
            answer = await gcs.command(MAV_CMD_NAV_LAND)
            return answer, await task
        finally:
            gcs.close()

    try:
        (result, texts), s = _run(scenario())
    finally:
        plant.stop()
    # THEN it is accepted with a STATUSTEXT, and the flight brakes, hovers and lands
    assert result == ACCEPTED and "landing" in " ".join(texts), texts
    phases = [p for _, p, _ in s["transitions"]]
    assert phases[-4:] == ["track", "hover", "land", "done"], s["transitions"]
    assert s["transitions"][-3][2].startswith("operator stop: braking from")


def test_check_passes_without_arming_or_writing_parameters(tmp_path):
    # GIVEN the plant as ArduPilot with its default parameters (GUID_OPTIONS 0)
    plant = Plant("ardupilot", tmp_path)
    try:
        base = ["check", "--connect", plant.url, "--profile", str(plant.profile),
                "--log-dir", str(tmp_path / "logs"), "--startup-timeout-s", "30"]
        # WHEN `offboard check` runs without --configure
        refused = offboard_main([*base, "--json", str(tmp_path / "refused.json")])
        # and with it
        passed = offboard_main([*base, "--configure", "--json", str(tmp_path / "ok.json")])
        params = _read_params(plant.plant_port, ("GUID_OPTIONS", "GUID_TIMEOUT"))
    finally:
        plant.stop()
    # THEN without it the check fails naming the parameter (exit 1); with it, it passes
    # (exit 0), lists what --configure would set, and nothing was written or armed
    s_refused = json.loads((tmp_path / "refused.json").read_text())
    assert refused == 1 and "GUID_OPTIONS" in s_refused["error"], s_refused
    s = json.loads((tmp_path / "ok.json").read_text())
    assert passed == 0 and s["result"] == "checked", s
    assert {c["name"] for c in s["params_to_change"]} >= {"GUID_OPTIONS", "GUID_TIMEOUT"}
    assert "params_changed" not in s
    assert [p for _, p, _ in s["transitions"]] == ["checks", "checked"]
    assert params == {"GUID_OPTIONS": 0.0, "GUID_TIMEOUT": 3.0}


def _read_params(port: int, names: tuple[str, ...]) -> dict[str, float]:
    """The plant's parameter values, read by a pymavlink ground station."""
    from pymavlink import mavutil

    with mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250) as gcs:
        got: dict[str, float] = {}
        deadline = time.monotonic() + 10.0
        while len(got) < len(names) and time.monotonic() < deadline:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            for n in names:
                if n not in got:
                    gcs.mav.param_request_read_send(1, 1, n.encode(), -1)
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None and m.param_id in names:
                got[m.param_id] = m.param_value
        return got


FLOOD = """
import socket, sys, time
from pymavlink.dialects.v20 import common as mavlink
port, count, rate = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
mav = mavlink.MAVLink(None, 1, 1)  # spoofs the autopilot: system 1, component 1
frame = mavlink.MAVLink_local_position_ned_message(0, 50.0, 50.0, -50.0, 0, 0, 0).pack(mav)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.monotonic()
for i in range(count):
    sock.sendto(frame, ("127.0.0.1", port))
    if i % 100 == 99:
        time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))
print(time.monotonic() - t0)
"""


def test_a_flood_from_another_address_is_dropped_and_the_flight_completes(tmp_path):
    # GIVEN a 7 s hover on the plant
    plant = Plant("px4", tmp_path)
    plant.profile.write_text(PROFILE.replace("duration_s = 3.0", "duration_s = 7.0"))

    async def scenario():
        task = asyncio.create_task(fly(plant.args(), log=plant.log))
        await _when(plant, "phase takeoff")
        # WHEN 200 datagrams of random bytes arrive from another port in the take-off
        rng = random.Random(0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for _ in range(200):
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                sock.sendto(b"\xfd" + data, ("127.0.0.1", plant.companion_port))
                await asyncio.sleep(0.005)
        await _when(plant, "phase track")
        # WHEN another local port sends 50,000 well-formed LOCAL_POSITION_NED frames that
        #      claim to be the autopilot (50 m away), 10,000 per second
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-c", FLOOD, str(plant.companion_port), "50000", "10000",
            stdout=subprocess.PIPE)
        out, _ = await flood.communicate()
        return float(out), await task

    try:
        flood_s, s = _run(scenario(), 120.0)
    finally:
        plant.stop()
    # THEN the companion had locked its link to the autopilot's address: every flood
    # datagram was dropped before decoding and counted, none reached the estimate, and
    # the flight completed
    assert plant.saw("vehicle link: accepting only the autopilot")
    assert_done(s)
    link = s["link"]
    # (the kernel may drop a few when the socket's buffer fills on a loaded machine)
    assert 49_700 <= link["rejected_rx"] <= 50_200, link  # none decoded: no parse errors

    assert link["parse_errors"] + link["bad_crc"] + link["unknown"] == 0, link
    rows = _rows(s["trace"])
    assert max(abs(r["x_m"]) for r in rows) < 1.0
    assert flood_s < 10.0  # the flood really ran within the hover (about 5 s)
