"""End to end: `offboard fly` against the bundled plant running as a separate process,
over real UDP on 127.0.0.1, both flavours. Each flight is a short hover profile."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import math
import os
import signal
import socket
import statistics
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from offboard.companion.app import fly, free_udp_port
from tests.plant_process import (
    PROFILE,
    ROUNDED_S,
    SITL_TELEMETRY_TIMEOUT_S,
    Plant,
    _run,
    _when,
    assert_done,
)
from tests.serial_relay import SerialRelay


@pytest.fixture(params=["px4", "ardupilot"])
def plant(request, tmp_path):
    p = Plant(request.param, tmp_path)
    yield p
    p.stop()


@pytest.fixture
def px4_plant(tmp_path):
    p = Plant("px4", tmp_path)
    yield p
    p.stop()


def _send_to_plant(plant: Plant, msg) -> None:
    mav = mavlink.MAVLink(None, 250, 190)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(msg.pack(mav), ("127.0.0.1", plant.plant_port))


def test_full_flight(plant):
    # GIVEN the plant (PX4 or ArduPilot flavour) on loopback
    # WHEN the companion flies the short hover profile, asking for OFFBOARD after only
    #      0.3 s of setpoints
    # THEN it goes through every phase to DONE, lands and disarms, tracks within a few cm,
    #      streams at >= 99 % of 250 Hz... (rate reported, asserted loosely here: the
    #      benchmark measures it), and leaves a tlog pymavlink reads and a trace.
    s = _run(fly(plant.args(prime_s=0.3), log=plant.log))
    assert_done(s)
    # PX4 checks the offboard signal (offboardCheck.cpp: a setpoint newer than
    # COM_OF_LOSS_T; no "proof of life" history, whatever the docs say): accepted at the
    # first request
    assert not plant.saw("offboard refused")
    phases = [p for _, p, _ in s["transitions"]]
    assert phases == ["checks", "prime", "arm", "offboard", "takeoff", "track", "hover",
                      "land", "done"] or phases == ["checks", "prime", "arm", "takeoff",
                                                    "track", "hover", "land", "done"]
    assert max(s["rmse_m"].values()) < 0.1
    assert s["setpoint_rate_hz"] > 150.0
    # ... and says how the loop kept time: tick intervals, late ticks, garbage collections
    ti = s["tick_interval_ms"]
    assert 0.0 < ti["p50"] <= ti["p99"] <= ti["max"]
    assert 0 <= s["late_ticks"] < s["updates"]
    assert s["gc_collections"] > 0 and 0.0 < s["gc_pause_max_ms"] < 1000.0
    # ArduPilot's EKF (2 s here, tests/plant_process.py) was waited for and reported;
    # with --configure the setpoint timeout was shortened and listed
    assert plant.flavor == "px4" or plant.saw("waiting for the autopilot: LOCAL_POSITION_NED")
    assert {"COM_OF_LOSS_T", "GUID_TIMEOUT"} & {c["name"] for c in s["params_changed"]}
    conn = mavutil.mavlink_connection(s["tlog"])
    kinds = set()
    while (m := conn.recv_match(blocking=False)) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "SET_ATTITUDE_TARGET", "LOCAL_POSITION_NED", "COMMAND_ACK"} <= kinds
    with open(s["trace"]) as f:
        rows = list(csv.DictReader(f))
    assert {r["phase"] for r in rows} >= {"takeoff", "track", "hover"}


def test_pilot_mode_change_yields(px4_plant):
    # GIVEN a flight in TRACK
    # WHEN someone else (a ground station) switches the vehicle to POSCTL
    # THEN the companion stops streaming at once and ends YIELDED (exit non-zero).
    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase track")
        _send_to_plant(px4_plant, mavlink.MAVLink_command_long_message(
            1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0))
        return await task

    s = _run(scenario())
    assert s["result"] == "yielded", s
    assert "posctl" in s["transitions"][-1][2]


def test_plant_killed_mid_flight(px4_plant):
    # GIVEN a flight in TRACK
    # WHEN the plant process dies
    # THEN the watchdog trips on stale telemetry, the hold command goes unanswered, the
    #      result is not "done" with a reason, and the logs are complete and readable.
    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase track")
        px4_plant.proc.kill()
        return await task

    s = _run(scenario())
    assert s["result"] == "failsafe", s
    assert "telemetry stale" in s["transitions"][-1][2]
    assert px4_plant.saw("hold/land command failed")
    assert os.path.getsize(s["tlog"]) > 10_000
    with open(s["trace"]) as f:
        assert sum(1 for _ in f) > 100


def test_a_pause_of_the_companion_is_not_taken_for_stale_telemetry(tmp_path):
    # GIVEN a flight in TRACK, the plant streaming telemetry all along
    # WHEN the companion's own process stops for 0.2 s (a loaded computer, a full garbage
    #      collection: the event loop blocked), twice the 100 ms staleness limit and below
    #      the autopilot's 0.3 s setpoint timeout (--configure), while the telemetry of
    #      those 0.2 s waits in its socket
    # THEN the watchdog judges the telemetry after reading what waited, finds it fresh,
    #      and the flight goes on to DONE.
    px4_plant = Plant("px4", tmp_path, lockstep=False)  # a real autopilot streams on

    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase track", task=task)
        await asyncio.sleep(0.3)
        time.sleep(0.2)  # noqa: ASYNC251 - blocks the event loop: nothing of ours runs
        return await task

    try:
        s = _run(scenario())
    finally:
        px4_plant.stop()
    assert s["result"] == "done", (s["transitions"][-1], px4_plant.lines[-5:])


def test_telemetry_dropout_triggers_hold_then_land(tmp_path):
    # GIVEN an 8 s hover and a plant that stops sending telemetry for 0.5 s at t = 12 s
    #       (plant time; the track phase runs from about 9 s to 17 s)
    # WHEN the companion flies
    # THEN its watchdog sees telemetry older than 100 ms, stops streaming, commands the
    #      autopilot's hold then land, and the flight ends in FAILSAFE (not "done").
    plant = Plant("px4", tmp_path, ("--fault", "dropout@12+0.5"), lockstep=False)
    plant.profile.write_text(PROFILE.replace("duration_s = 3.0", "duration_s = 8.0"))
    try:
        s = _run(fly(plant.args(), log=plant.log))
    finally:
        plant.stop()
    assert s["result"] == "failsafe", s
    assert "telemetry stale" in s["transitions"][-1][2]
    assert plant.saw("autopilot hold commanded") and plant.saw("autopilot land commanded")


class _Router(asyncio.DatagramProtocol):
    """A UDP router between the plant and the companion, as mavlink-router or MAVProxy
    is: the plant sends to its fixed port; it forwards to the companion from a socket of
    its own, whose port is new after a restart; the companion's answers go to the plant."""

    def __init__(self, port: int, companion_port: int) -> None:
        self.port, self.companion = port, ("127.0.0.1", companion_port)
        self.plant_side = self.out = None
        self.plant_address = None
        self.out_ports: list[int] = []

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.plant_side, _ = await loop.create_datagram_endpoint(
            lambda: _Forward(self._from_plant), local_addr=("127.0.0.1", self.port))
        await self._open_out()

    async def _open_out(self) -> None:
        self.out, _ = await asyncio.get_running_loop().create_datagram_endpoint(
            lambda: _Forward(self._from_companion), local_addr=("127.0.0.1", 0))
        self.out_ports.append(self.out.get_extra_info("sockname")[1])

    async def restart(self, gap_s: float) -> None:
        out, self.out = self.out, None
        out.close()
        await asyncio.sleep(gap_s)
        await self._open_out()

    def _from_plant(self, data: bytes, address) -> None:
        self.plant_address = address
        if self.out is not None:
            self.out.sendto(data, self.companion)

    def _from_companion(self, data: bytes, address) -> None:
        if self.plant_address is not None:
            self.plant_side.sendto(data, self.plant_address)

    def close(self) -> None:
        for t in (self.plant_side, self.out):
            if t is not None:
                t.close()


class _Forward(asyncio.DatagramProtocol):
    def __init__(self, handler) -> None:
        self.datagram_received = lambda data, address: handler(data, address)


def test_a_router_restart_in_flight_keeps_the_vehicle_link(tmp_path):
    # GIVEN the plant behind a UDP router (the plant sends to the router's fixed port, the
    #       router forwards from a port of its own), the companion locked to the autopilot
    plant = Plant("px4", tmp_path)
    plant.profile.write_text(PROFILE.replace("duration_s = 3.0", "duration_s = 8.0"))
    companion_port = free_udp_port()
    router = _Router(plant.companion_port, companion_port)

    async def scenario():
        await router.start()
        try:
            task = asyncio.create_task(fly(dataclasses.replace(
                plant.args(telemetry_timeout_s=0.1),  # the default watchdog: the gap is 3 x it
                connect=f"udpin://127.0.0.1:{companion_port}"), log=plant.log))
            await _when(plant, "phase track", task=task)
            # WHEN the router restarts in the track: 0.3 s without traffic, then it
            #      forwards from a new port
            await router.restart(0.3)
            return await task
        finally:
            router.close()

    try:
        s = _run(scenario())
    finally:
        plant.stop()
    # THEN the gap is a telemetry failsafe as any is (longer than the 100 ms watchdog),
    #      but the link follows the autopilot to the router's new port (its HEARTBEAT
    #      there): the hold and the land reach the autopilot and are acknowledged
    assert len(router.out_ports) == 2 and router.out_ports[0] != router.out_ports[1]
    assert s["result"] == "failsafe", s["transitions"]
    assert "telemetry stale" in s["transitions"][-1][2]
    assert plant.saw(f"now talks from ('127.0.0.1', {router.out_ports[1]})"), plant.lines
    assert plant.saw("autopilot hold commanded") and plant.saw("autopilot land commanded")


def test_serial_link_at_921600_flies_at_250_hz_and_57600_is_refused(tmp_path):
    # GIVEN the plant on one end of a serial line that carries baud / 10 bytes per second
    #       (two pty pairs and a relay: tests/serial_relay.py), the companion on the other
    # WHEN the companion flies over it at 921600 baud, as a Raspberry Pi on a flight
    #      controller's TELEM port
    # THEN its link budget fits every stream at 250 Hz (LOCAL_POSITION_NED 40 B,
    #      ATTITUDE_QUATERNION 60 B, HIGHRES_IMU 75 B per frame: 43.8 kB/s of 92.2 kB/s)
    #      and the flight is done; at 57600 baud (MAVSDK's and MAVProxy's default) it is
    #      refused before arming, saying what the link carries and what to set.
    results = {}
    for baud in (921600, 57600):
        (tmp_path / str(baud)).mkdir()
        with SerialRelay(baud) as line:
            plant = Plant("px4", tmp_path / str(baud), ("--mavlink", f"serial://{line.a}:{baud}"),
                          lockstep=False)
            try:
                # the line's budget is the subject, not the watchdog: the simulated
                # autopilot shares this host (a real one has its own processor), so the
                # SITLs' margin; beside two CPU hogs the real-time plant went 101 ms
                # without a sample in PRIME (a fresh-clone make test, Dec 22)
                results[baud] = _run(fly(dataclasses.replace(
                    plant.args(telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S),
                    connect=f"serial://{line.b}:{baud}"), log=plant.log))
            finally:
                plant.stop()
            results[baud]["lines"] = plant.lines
    fast, slow = results[921600], results[57600]
    assert fast["result"] == "done", fast["transitions"]
    assert any("serial link at 921600 baud: streams at 250 Hz" in line
               for line in fast["lines"]), fast["lines"]
    assert fast["setpoint_rate_hz"] > 150.0
    assert slow["result"] == "failed", slow["transitions"]
    why = slow.get("error", "")
    assert "57600 baud cannot carry" in why and "921600" in why, why
    assert not any(p == "arm" for _t, p, _w in slow["transitions"])


def test_a_computer_too_slow_to_fly_ends_in_the_autopilots_hold(tmp_path, monkeypatch):
    # GIVEN a companion whose every telemetry message is handled 45 ms after it arrived
    #       (a computer too busy to keep up: 1.5 x the 30 ms of sample age at which an
    #       unshaped inner loop is late, tick.LATE_LIMIT_S; the watchdog's 100 ms is not
    #       reached: the messages keep coming, and 2 s of them pass before the guard acts)
    from offboard.companion.vehicle import VehicleSession

    handle = VehicleSession.handle

    def late(self, msg, rx_s=None):
        asyncio.get_running_loop().call_later(0.045, handle, self, msg, rx_s)

    monkeypatch.setattr(VehicleSession, "handle", late)
    plant = Plant("px4", tmp_path, lockstep=False)  # an autopilot that does not wait
    try:
        s = _run(fly(plant.args(late_limit_s=None), log=plant.log))  # the guard's own
    finally:
        plant.stop()
    # THEN once in the air most ticks are late and the flight ends in FAILSAFE saying so:
    #      the autopilot's hold, then its landing
    assert s["result"] == "failsafe", s["transitions"]
    assert "control loop too late" in s["transitions"][-1][2], s["transitions"][-1]
    assert s["transitions"][-2][1] == "takeoff"
    assert plant.saw("autopilot hold commanded") and plant.saw("autopilot land commanded")


def test_telemetry_timeout_option_rides_through_a_shorter_dropout(tmp_path):
    # GIVEN the same hover and a 0.2 s telemetry dropout at t = 12 s (twice the default
    #       100 ms limit, below the autopilot's 0.3 s setpoint timeout that --configure sets)
    # WHEN the companion flies with --telemetry-timeout-s 0.3 (a simulator whose clock
    #       stalls on a shared computer)
    # THEN no watchdog failsafe: the flight ends DONE, the gap logged nowhere as stale.
    plant = Plant("px4", tmp_path, ("--fault", "dropout@12+0.2"), lockstep=False)
    plant.profile.write_text(PROFILE.replace("duration_s = 3.0", "duration_s = 8.0"))
    try:
        s = _run(fly(plant.args(telemetry_timeout_s=0.3), log=plant.log))
    finally:
        plant.stop()
    assert_done(s)
    assert not any("stale" in why for _t, _phase, why in s["transitions"])


def test_telemetry_timeout_option_is_range_checked(capsys):
    # a watchdog of 0 or of several seconds is refused with the allowed range, exit 2
    from offboard.cli import main as offboard_main
    for bad in ("0", "5", "soon"):
        with pytest.raises(SystemExit) as stop:
            offboard_main(["fly", "--telemetry-timeout-s", bad])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert "--telemetry-timeout-s" in err and ("0.02 .. 1 s" in err or "seconds" in err), err


def test_telemetry_gap_during_the_autopilots_landing_does_not_command_hold(px4_plant):
    # GIVEN a flight handed to the autopilot's LAND (the companion streams nothing then)
    # WHEN telemetry stops for 0.4 s (the plant process paused), four times the 100 ms at
    #      which the control loop's watchdog trips
    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase land")
        px4_plant.proc.send_signal(signal.SIGSTOP)
        await asyncio.sleep(0.4)
        px4_plant.proc.send_signal(signal.SIGCONT)
        return await task

    s = _run(scenario())
    # THEN the companion says so and waits: no FAILSAFE, no HOLD over the landing, DONE
    phases = [p for _, p, _ in s["transitions"]]
    assert phases[-2:] == ["land", "done"] and "failsafe" not in phases, s["transitions"]
    assert px4_plant.saw("during the autopilot's landing: waiting for it to disarm")
    assert not px4_plant.saw("autopilot hold commanded")


# (log line that marks the phase, the phases that must end the flight)
CTRL_C_CASES = {
    "prime": ("phase prime", ["prime", "aborted"]),
    "lift-off": ("lift-off: level", ["takeoff", "land", "done"]),
    "take-off climb": ("takeoff reference", ["takeoff", "hover", "land", "done"]),
    # half a second after the climb ("take-off: climb C s, transfer T s ...", T >= 1 s; the
    # hover 3 m north of the take-off, so that there is a transfer)
    "take-off transfer": ("take-off: climb", ["takeoff", "hover", "land", "done"]),
    "track": ("phase track", ["track", "hover", "land", "done"]),
    "final hover": ("phase hover", ["hover", "hover", "land", "done"]),
}


@pytest.mark.parametrize(("flavor", "case"), [
    *(("px4", c) for c in CTRL_C_CASES),
    # ArduPilot differs before the legs: GUIDED before arming, motors 2 s after arming
    ("ardupilot", "prime"), ("ardupilot", "lift-off"), ("ardupilot", "take-off climb")])
def test_ctrl_c_answers_in_every_phase(tmp_path, flavor, case):
    # GIVEN a flight in the phase of ``case``
    marker, tail = CTRL_C_CASES[case]
    plant = Plant(flavor, tmp_path)
    if case == "take-off transfer":
        plant.profile.write_text(PROFILE.replace("position_m = [0.0, 0.0, -2.5]",
                                                 "position_m = [3.0, 0.0, -2.5]"))

    async def scenario():
        task = asyncio.create_task(fly(plant.args(), log=plant.log))
        await _when(plant, marker, task=task)
        if case == "take-off transfer":
            line = next(x for x in plant.lines if marker in x)
            await asyncio.sleep(float(line.split("climb ")[1].split()[0]) + 0.5)
        # WHEN the operator presses Ctrl-C once (SIGINT to this process)
        os.kill(os.getpid(), signal.SIGINT)
        pressed = time.monotonic()
        return pressed, await task

    try:
        pressed, s = _run(scenario())
    finally:
        plant.stop()
    assert plant.saw("Ctrl-C: stopping"), plant.lines[-5:]
    phases = [p for _, p, _ in s["transitions"]]
    # THEN the flight ends the way that phase must: before lift-off nothing flies (ABORTED,
    # never armed in PRIME); in the air the current leg ends, the vehicle brakes to rest
    # where it is, hovers and lands
    assert phases[-len(tail):] == tail, s["transitions"]
    assert s["result"] == tail[-1]
    # and it answered within 0.5 s: the first transition after the press
    answer = min(t for t, _, _ in s["transitions"] if t >= pressed - ROUNDED_S)
    assert answer - pressed < 0.5, (answer - pressed, s["transitions"])
    if case == "prime":
        assert "arm" not in phases
    if tail[1] == "hover":  # the stop leg holds near where the vehicle was
        why = [w for _, p, w in s["transitions"] if w.startswith("operator stop")]
        assert why and "braking from" in why[0], s["transitions"]


def test_second_ctrl_c_hands_over_to_the_autopilots_hold(px4_plant):
    # GIVEN a flight in TRACK, stopped by a first Ctrl-C (braking to hover)
    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase track")
        os.kill(os.getpid(), signal.SIGINT)
        await _when(px4_plant, "operator stop")
        # WHEN the operator presses Ctrl-C again
        os.kill(os.getpid(), signal.SIGINT)
        return await task

    s = _run(scenario())
    # THEN the companion stops streaming and commands the autopilot's hold (no landing:
    # the operator takes over), and the autopilot reports that mode
    assert s["result"] == "failsafe", s["transitions"]
    assert s["transitions"][-1][2] == "operator asked for hold"
    assert px4_plant.saw("autopilot hold commanded")
    assert not px4_plant.saw("autopilot land commanded")
    mode = px4_plant.wait_mode("LOITER")
    assert mode == "LOITER", mode  # PX4's AUTO.LOITER: its hold


def test_geofence_breach_in_flight_holds(tmp_path):
    # GIVEN a 10 m box fence around an 8 s hover, and a plant whose position estimate
    #       jumps 8 m north at t = 12 s for 0.2 s (sensor spike: what the companion sees;
    #       the track phase runs from about 9 s to 17 s of plant time)
    # WHEN the companion flies
    # THEN it sees the estimate leave the fence, stops streaming and commands hold, then land.
    plant = Plant("px4", tmp_path, ("--fault", "spike:position:8,0,0@12+0.2"))
    plant.profile.write_text(PROFILE.replace("duration_s = 3.0", "duration_s = 8.0") + """
[geofence]
kind = "box"
min_m = [-5.0, -5.0, -10.0]
max_m = [5.0, 5.0, 1.0]
""")
    try:
        s = _run(fly(plant.args(), log=plant.log))
    finally:
        plant.stop()
    assert s["result"] == "failsafe", s
    assert "geofence" in s["transitions"][-1][2]
    assert plant.saw("autopilot hold commanded")


NOISY_HOVER = """
[profile]
name = "noisy_hover"
description = "6 s hover 2.5 m up with twice the plant's default position/velocity noise"
[trajectory]
type = "hover"
position_m = [0.0, 0.0, -2.5]
duration_s = 6.0
[airframe]
mass_kg = 3.0
[sensors]
position_noise_m = 0.04
velocity_noise_m_s = 0.1
"""


def test_noisy_estimate_on_arducopters_default_shaping_does_not_limit_cycle(tmp_path):
    # GIVEN the ArduCopter SITL quad on ArduPilot's default rate shaping (ATC_ACCEL_R/P_MAX
    # 19.2 rad/s^2: the companion is not allowed to --configure it away) and a noisy
    # estimate (0.04 m / 0.1 m/s white at 250 Hz). Without the attitude-command low-pass
    # this hover limit-cycled at +-45 deg of pitch (std 44-48 deg in two runs): the noise
    # keeps ArduPilot's rate-target slew limiter saturated.
    profile = tmp_path / "noisy_hover.toml"
    profile.write_text(NOISY_HOVER)
    p = Plant("ardupilot", tmp_path, ("--vehicle", "arducopter_sitl_quad", "--param",
                                      "GUID_OPTIONS=8", "--profile", str(profile)))
    try:
        args = dataclasses.replace(p.args(), profile=str(profile), configure=False)
        s = _run(fly(args, log=lambda _line: None))
    finally:
        p.stop()
    assert_done(s)
    # THEN it does not limit-cycle: the tilt's RMS stays under 15 deg and no sample passes
    # 40 deg (the limit cycle: +-45-68 deg, std 44-48 deg), and the position holds within
    # 0.2 m. Measured with the low-pass: RMS 4-10 deg, peaks 10-16 deg on an idle machine,
    # 26 deg with the suite's second worker beside it (this hover is marginal: open)
    (trace,) = (tmp_path / "logs").glob("*.csv")
    rows = [r for r in csv.DictReader(trace.open()) if r["phase"] == "track"]
    assert len(rows) > 1000
    tilt = [math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (float(r["qx"]) ** 2
                                                                  + float(r["qy"]) ** 2)))))
            for r in rows]
    assert math.sqrt(statistics.fmean(x * x for x in tilt)) < 15.0, tilt
    assert max(tilt) < 40.0, max(tilt)
    assert max(s["rmse_m"].values()) < 0.2, s["rmse_m"]


class _FailingController:
    """The real controller until ``after`` updates into TRACK, then ``fault``."""

    def __init__(self, inner, fault: str) -> None:
        self.inner, self.fault, self.track_updates = inner, fault, 0

    def reset(self) -> None:
        self.inner.reset()

    def update(self, state, ref, dt_s):
        sp = self.inner.update(state, ref, dt_s)
        if ref.t_s > 1.0 and abs(ref.position_m[2] + 2.5) < 0.3:  # hovering at 2.5 m
            self.track_updates += 1
            if self.track_updates > 250:
                if self.fault == "nan":
                    return dataclasses.replace(sp, thrust_normalized=math.nan)
                raise ZeroDivisionError("injected")
        return sp


@pytest.mark.parametrize("fault", ["nan", "exception"])
def test_bad_controller_output_is_never_sent_and_holds(px4_plant, monkeypatch, fault):
    # GIVEN a controller that, once hovering, returns a NaN thrust or raises
    import offboard.companion.app as app

    real = app.controller_factory

    def factory(name, cfg, mass, drag):
        make = real(name, cfg, mass, drag)
        return lambda tm, inner: _FailingController(make(tm, inner), fault)

    monkeypatch.setattr(app, "controller_factory", factory)
    s = _run(fly(px4_plant.args(), log=px4_plant.log))
    # THEN the companion stops streaming and hands over to the autopilot's hold (and land),
    # naming the reason, and no SET_ATTITUDE_TARGET with a non-finite field left it
    assert s["result"] == "failsafe", s["transitions"]
    why = s["transitions"][-1][2]
    assert ("non-finite setpoint" in why) if fault == "nan" else \
        ("controller update failed: ZeroDivisionError: injected" in why), why
    assert px4_plant.saw("autopilot hold commanded")
    tlog = mavutil.mavlink_connection(s["tlog"])
    sent = 0
    while (m := tlog.recv_match(type="SET_ATTITUDE_TARGET")) is not None:
        sent += 1
        assert all(map(math.isfinite, (m.body_roll_rate, m.body_pitch_rate,
                                       m.body_yaw_rate, m.thrust)))
    assert sent > 250


@pytest.mark.parametrize("wait", ["connect", "checks"])
def test_ctrl_c_while_waiting_for_the_autopilot_stops_at_once(tmp_path, wait):
    # GIVEN the companion waiting for the autopilot: for its HEARTBEAT (nothing on the
    #       port), or in its checks (ArduPilot's EKF reports ready only after 60 s)
    plant = Plant("ardupilot", tmp_path, extra=("--ekf-delay-s", "60"))
    args = plant.args()
    if wait == "connect":
        plant.stop()
        args = dataclasses.replace(args, connect=f"udpin://127.0.0.1:{free_udp_port()}")
    marker = "waiting up to" if wait == "connect" else "waiting for the autopilot:"

    async def scenario():
        task = asyncio.create_task(fly(args, log=plant.log))
        await _when(plant, marker, task=task)
        # WHEN the operator presses Ctrl-C once
        os.kill(os.getpid(), signal.SIGINT)
        pressed = time.monotonic()
        s = await task
        return time.monotonic() - pressed, s

    try:
        took_s, s = _run(scenario())
    finally:
        plant.stop()
    # THEN the wait ends and so does the flight: ABORTED where it was, nothing armed or
    #      streamed (measured 2-20 ms from the signal to fly's return on this machine; the
    #      bound leaves room for a loaded one)
    phases = [p for _, p, _ in s["transitions"]]
    assert s["result"] == "aborted", s["transitions"]
    assert s["transitions"][-1][2] == f"operator stop in {wait}"
    assert "prime" not in phases and "arm" not in phases
    assert took_s < 0.25, took_s
    assert plant.saw(f"Ctrl-C: stopping: nothing armed yet (in {wait})")


def test_third_ctrl_c_exits_without_waiting_for_the_holds_answer(px4_plant):
    # GIVEN a flight in TRACK stopped by a first Ctrl-C, then the autopilot frozen (SIGSTOP:
    #       no answer will come) and a second Ctrl-C (the hold commanded, its ACK awaited
    #       with retries: about 3 s)
    async def scenario():
        task = asyncio.create_task(fly(px4_plant.args(), log=px4_plant.log))
        await _when(px4_plant, "phase track", task=task)
        os.kill(os.getpid(), signal.SIGINT)
        await _when(px4_plant, "operator stop", task=task)
        px4_plant.proc.send_signal(signal.SIGSTOP)
        try:
            os.kill(os.getpid(), signal.SIGINT)
            await _when(px4_plant, "Ctrl-C again", task=task)
            await asyncio.sleep(0.2)
            # WHEN the operator presses Ctrl-C a third time
            os.kill(os.getpid(), signal.SIGINT)
            pressed = time.monotonic()
            s = await task
            return time.monotonic() - pressed, s
        finally:
            px4_plant.proc.send_signal(signal.SIGCONT)

    took_s, s = _run(scenario())
    # THEN the companion exits at once (measured 2-20 ms), the flight ended in the
    #      failsafe the second press began, and no hold was confirmed
    assert took_s < 0.25, took_s
    assert s["result"] == "failsafe", s["transitions"]
    assert s["transitions"][-1][2] == "operator asked for hold"
    assert px4_plant.saw("Ctrl-C a third time: exiting now")
    assert not px4_plant.saw("autopilot hold commanded")
