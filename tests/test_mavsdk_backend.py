"""The MAVSDK backend (offboard.companion.mavsdk_backend) on loopback: its guard against MAVSDK's
20 Hz re-sending of the last setpoint (against a fake autopilot socket), and a full
FlightManager flight through MAVSDK against the bundled plant (px4 flavour), compared
with the pymavlink backend on the same short hover profile in one session."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

pytest.importorskip("mavsdk")

from offboard.companion.app import (
    controller_factory,
    fly,
    free_udp_port,
    vehicle_mass_kg,
)
from offboard.companion.flight import FlightManager, FlightOptions, Phase
from offboard.companion.mavsdk_backend import MavsdkSession, open_mavsdk_session
from offboard.config.controller import load_controller_config
from offboard.config.profile import load_profile
from offboard.mavlink.dialect import Flavor, Mode
from tests.plant_process import Plant, _run, _when

MSG_SET_ATTITUDE_TARGET = 82


async def fly_mavsdk(plant: Plant, rate_hz: float = 250.0, linger_s: float = 0.0) -> dict:
    """FlightManager through MavsdkSession, wired as offboard.companion.app.fly wires it; with
    ``linger_s``, the session stays open that long after the flight and ``mode_after``
    says the vehicle's mode then."""
    profile = load_profile(str(plant.profile))
    cfg = load_controller_config(profile.controller, str(profile.path))
    mass = vehicle_mass_kg(plant.args(), profile)
    session = await open_mavsdk_session(plant.url)
    try:
        manager = FlightManager(
            session, profile.trajectory,
            controller_factory("proposed", cfg, mass), mass,
            FlightOptions(rate_hz=rate_hz, configure=True), log=plant.log)
        phase = await manager.run()
        s = {"result": phase.value,
             "transitions": [(round(t, 3), p.value, why) for t, p, why in manager.transitions]}
        s.update(manager.tracking_summary(profile.score.response_tolerance_m,
                                          profile.score.response_hold_s))
        s.update(manager.stats.summary())
        if linger_s:
            await asyncio.sleep(linger_s)
            s["mode_after"] = session.status.mode
        s["stale_resends_dropped"] = session.stale_resends_dropped
        return s
    finally:
        session.close()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """One flight per backend, each against its own fresh plant, in this one session."""
    out = {}
    for backend in ("pymavlink", "mavsdk"):
        tmp = tmp_path_factory.mktemp(backend)
        plant = Plant("px4", tmp)
        try:
            out[backend] = _run(fly(plant.args(backend=backend), log=plant.log))
            out[backend]["log_tail"] = plant.lines[-3:]
        finally:
            plant.stop()
    return out


def test_mavsdk_backend_full_flight(flights):
    # GIVEN the plant (px4 flavour) on loopback and a MavsdkSession on it
    # WHEN the real FlightManager flies the short hover profile with the proposed controller
    # THEN it goes through every phase to DONE and tracks within a few cm.
    s = flights["mavsdk"]
    assert s["result"] == Phase.DONE.value, s
    phases = [p for _, p, _ in s["transitions"]]
    assert phases == ["checks", "prime", "arm", "offboard", "takeoff", "track", "hover",
                      "land", "done"], phases
    assert max(s["rmse_m"].values()) < 0.1, s["rmse_m"]
    assert s["setpoint_rate_hz"] > 150.0, s


def test_mavsdk_backend_full_flight_ardupilot(tmp_path):
    # GIVEN the plant in its ArduPilot flavour (GUID_OPTIONS 0 at boot)
    # WHEN the FlightManager flies the short hover profile through MAVSDK with --configure
    # THEN GUID_OPTIONS bit 3 is set through MAVSDK's Param plugin, MAVSDK's offboard start
    #      maps to GUIDED, and the flight reaches DONE tracking within a few cm.
    plant = Plant("ardupilot", tmp_path)
    try:
        s = _run(fly_mavsdk(plant))
    finally:
        plant.stop()
    assert s["result"] == "done", (s, plant.lines[-5:])
    assert any("GUID_OPTIONS 0 -> 8" in line for line in plant.lines)
    assert max(s["rmse_m"].values()) < 0.1, s["rmse_m"]


def test_both_backends_write_the_documented_summary(flights):
    # GIVEN one flight per backend on the same profile
    # THEN each summary has the keys and types the README's schema lists
    for name, s in flights.items():
        assert s["result"] == "done", (name, s)
        assert s["backend"] == name
        for key in ("profile", "tlog", "trace"):
            assert isinstance(s[key], str), (name, key)
        assert all(len(t) == 3 and isinstance(t[0], float) for t in s["transitions"])
        for key in ("md_m", "rmse_m"):
            assert set(s[key]) == {"x", "y", "z"}, (name, key)
        assert set(s["response_time_s"]) == {"x", "y"}
        assert set(s["e2e_latency_us"]) == {"p50", "p99"}
        assert 0.0 < s["e2e_latency_us"]["p50"] <= s["e2e_latency_us"]["p99"]
        assert isinstance(s["updates"], int) and s["updates"] > 0
        for key in ("setpoint_rate_hz", "requested_rate_hz", "max_error_m"):
            assert isinstance(s[key], float), (name, key)
        assert all(set(c) == {"name", "old", "new"} for c in s["params_changed"])
        assert isinstance(s["link"], dict)
        assert not any(k.startswith("e2e_latency_us_") for k in s)  # the old flat keys


# -- the guard against MAVSDK's setpoint re-sending, against a fake autopilot -----------------


class FakeAutopilot:
    """A UDP socket that sends PX4 HEARTBEATs to MAVSDK and counts SET_ATTITUDE_TARGETs."""

    def __init__(self, mavsdk_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", mavsdk_port)
        self.mav = mavlink.MAVLink(None, 1, 1)
        self.rx = mavlink.MAVLink(None, 0, 0)
        self.setpoints: list[float] = []

    def beat(self) -> None:
        hb = mavlink.MAVLink_heartbeat_message(2, 12, 1, 3 << 16, 3, 3)  # PX4, POSCTL
        self.sock.sendto(hb.pack(self.mav), self.dest)

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_msgId() == MSG_SET_ATTITUDE_TARGET:
                    self.setpoints.append(time.monotonic())

    async def run(self, seconds: float) -> int:
        """Beat at 10 Hz and count setpoints for ``seconds``; the number received."""
        n0 = len(self.setpoints)
        end = time.monotonic() + seconds
        next_beat = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_beat:
                self.beat()
                next_beat = time.monotonic() + 0.1
            self.drain()
            await asyncio.sleep(0.005)
        return len(self.setpoints) - n0


def test_resend_guard_stops_mavsdk_repeating_the_last_setpoint():
    # GIVEN a MavsdkSession on a fake PX4 (heartbeats only)
    # WHEN one setpoint is sent and none follows
    # THEN with the guard no repeat leaves (MAVSDK sends a new setpoint at once and once
    #      more when its re-send timer is registered, then every 50 ms: the guard drops the
    #      timer before the first repeat); without the guard MAVSDK repeats it at ~20 Hz
    #      until drop_setpoint_resend(), then nothing leaves.
    async def scenario():
        port = free_udp_port()
        fake = FakeAutopilot(port)
        session = await open_mavsdk_session(f"udpin://127.0.0.1:{port}")
        try:
            fake.beat()
            task = asyncio.create_task(session.wait_heartbeat(10.0))
            while not task.done():
                await fake.run(0.1)
            st = await task
            assert st.flavor is Flavor.PX4 and st.mode is Mode.POSCTL
            await fake.run(0.3)
            out = {}
            for guard in ("on", "off"):
                if guard == "off":
                    session.resend_guard_s = float("inf")  # MAVSDK's own behaviour
                fake.setpoints.clear()
                t0 = time.monotonic()
                session.send_rates_thrust(0, (0.0, 0.0, 0.1), 0.2)
                await fake.run(0.6)
                out[guard] = [t - t0 for t in fake.setpoints]
            dropped = session.stale_resends_dropped
            session.drop_setpoint_resend()
            await fake.run(0.1)
            after_drop = await fake.run(0.4)
            return out, dropped, after_drop
        finally:
            session.close()
            fake.sock.close()

    out, dropped, after_drop = _run(scenario(), 30.0)
    # Counted, not timed: with the guard the send is one or two frames and no periodic
    # repeat follows in 0.6 s (MAVSDK's first would come 50 ms after the send); without
    # it the repeats go on (about 12 at 20 Hz; at least 5 even on a loaded machine).
    assert 1 <= len(out["on"]) <= 2, out["on"]
    assert dropped == 1
    assert len(out["off"]) >= 5, out["off"]
    assert after_drop == 0


def test_set_mode_offboard_without_a_setpoint_is_refused():
    # GIVEN a session that never sent a setpoint
    # WHEN OFFBOARD is asked for
    # THEN it raises CommandError (MAVSDK's NO_SETPOINT_SET) without calling MAVSDK.
    from offboard.companion.vehicle import CommandError

    session = MavsdkSession(mavsdk=None)
    session.system = object()
    with pytest.raises(CommandError, match="NO_SETPOINT_SET"):
        _run(session.set_mode(Mode.OFFBOARD), 5.0)


# -- safety exits through MAVSDK ------------------------------------------------------------


@pytest.fixture
def px4_plant(tmp_path):
    p = Plant("px4", tmp_path)
    yield p
    p.stop()


def test_pilot_mode_change_yields_without_overriding_the_pilot(px4_plant):
    # GIVEN a MAVSDK-backed flight in TRACK
    # WHEN a ground station switches the vehicle to POSCTL
    # THEN the flight ends YIELDED, and the backend's stale-setpoint guard drops MAVSDK's
    #      re-sending without commanding anything: the vehicle stays in POSCTL.
    async def scenario():
        task = asyncio.create_task(fly_mavsdk(px4_plant, linger_s=1.5))
        await _when(px4_plant, "phase track")
        mav = mavlink.MAVLink(None, 250, 190)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(mavlink.MAVLink_command_long_message(
                1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0).pack(mav),
                ("127.0.0.1", px4_plant.plant_port))
        return await task

    s = _run(scenario())
    assert s["result"] == "yielded", s
    assert "posctl" in s["transitions"][-1][2]
    assert s["stale_resends_dropped"] >= 1
    assert s["mode_after"] is Mode.POSCTL


def test_plant_killed_mid_flight_fails_safe(px4_plant):
    # GIVEN a MAVSDK-backed flight in TRACK
    # WHEN the plant process dies
    # THEN the watchdog trips on stale telemetry, the hold/land commands fail (timeouts,
    #      bounded), and the result is FAILSAFE, not a hang.
    async def scenario():
        task = asyncio.create_task(fly_mavsdk(px4_plant))
        await _when(px4_plant, "phase track")
        px4_plant.proc.kill()
        return await task

    t0 = time.monotonic()
    s = _run(scenario())
    assert s["result"] == "failsafe", s
    assert "telemetry stale" in s["transitions"][-1][2]
    assert any("hold/land command failed" in line for line in px4_plant.lines)
    assert time.monotonic() - t0 < 60.0


def test_mavsdk_backend_hands_arducopter_to_its_hold(tmp_path):
    # GIVEN a MAVSDK-backed flight on the ArduPilot plant, in TRACK, stopped by a first
    #       Ctrl-C (MAVSDK's Action.hold() answers UNSUPPORTED on ArduCopter)
    import os
    import signal

    plant = Plant("ardupilot", tmp_path)
    try:
        async def scenario():
            task = asyncio.create_task(fly(plant.args(backend="mavsdk"), log=plant.log))
            await _when(plant, "phase track", task=task)
            os.kill(os.getpid(), signal.SIGINT)
            await _when(plant, "operator stop", task=task)
            # WHEN the operator presses Ctrl-C again
            os.kill(os.getpid(), signal.SIGINT)
            return await task

        s = _run(scenario())
        # THEN the companion commands the hold and the autopilot takes it: LOITER
        assert s["result"] == "failsafe", s["transitions"]
        assert plant.saw("autopilot hold commanded"), plant.lines[-5:]
        mode = plant.wait_mode("LOITER")
        assert mode == "LOITER", mode
    finally:
        plant.stop()
