"""The MAVLink side of the bundled plant: the autopilot emulation in lockstep, and the UDP
server with a real pymavlink codec on loopback (ephemeral ports, every wait bounded)."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import struct
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.config.controller import load_controller_config
from sitl_plant.autopilot import (
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_TEMPORARILY_REJECTED,
    RESULT_UNSUPPORTED,
    Autopilot,
    Mode,
    make_autopilot,
)
from sitl_plant.autopilot.ardupilot import ARMING_DELAY_S
from sitl_plant.cli import main as cli_main
from sitl_plant.mavlink_link import HEARTBEAT, LinkConfig, MavlinkServer, parse_endpoints
from sitl_plant.physics import load_vehicle

VEHICLE = load_vehicle("x390")
CFG = load_controller_config()
WAIT_S = 5.0  # upper bound of any single wait on the network
_REPLIES = frozenset({"COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "AUTOPILOT_VERSION"})


def _autopilot(flavor: str = "px4") -> Autopilot:
    return make_autopilot(flavor, VEHICLE, CFG, seed=0)


def _stream_rates(ap: Autopilot, duration_s: float, thrust: float, hz: float = 50.0) -> None:
    """Lockstep: SET_ATTITUDE_TARGET (type_mask 128, zero rates) at ``hz`` for ``duration_s``."""
    every = int(round(1.0 / hz / 0.001))
    for k in range(int(round(duration_s / 0.001))):
        if k % every == 0:
            assert ap.set_attitude_target(128, (0.0, 0.0, 0.0), thrust)
        ap.step()


def _offboard_climb(ap: Autopilot) -> None:
    """One fresh setpoint, OFFBOARD, arm, then 2 s of slightly-above-hover thrust: airborne."""
    assert ap.set_attitude_target(128, (0.0, 0.0, 0.0), 0.0)
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    assert ap.arm().result == RESULT_ACCEPTED
    _stream_rates(ap, 2.0, VEHICLE.hover_thrust_linear + 0.1)
    assert ap.airborne and ap.plant.position_m[2] < -0.3


# -- heartbeat encoding ------------------------------------------------------------------

@pytest.mark.parametrize(("flavor", "mode", "name"), [
    ("px4", Mode.MANUAL, "MANUAL"),
    ("px4", Mode.ALTCTL, "ALTCTL"),
    ("px4", Mode.POSCTL, "POSCTL"),
    ("px4", Mode.TAKEOFF, "TAKEOFF"),  # pymavlink names AUTO.<sub> by the sub mode alone
    ("px4", Mode.HOLD, "LOITER"),
    ("px4", Mode.MISSION, "MISSION"),
    ("px4", Mode.RTL, "RTL"),
    ("px4", Mode.LAND, "LAND"),
    ("px4", Mode.OFFBOARD, "OFFBOARD"),
    ("ardupilot", Mode.MANUAL, "STABILIZE"),
    ("ardupilot", Mode.OFFBOARD, "GUIDED"),
    ("ardupilot", Mode.HOLD, "LOITER"),
    ("ardupilot", Mode.RTL, "RTL"),
    ("ardupilot", Mode.LAND, "LAND"),
])
def test_heartbeat_custom_mode_decodes_to_mode_name(flavor, mode, name):
    # GIVEN an autopilot forced into ``mode``
    # WHEN its HEARTBEAT is packed and decoded by pymavlink
    # THEN mavutil.mode_string_v10 names the mode as it would for the real autopilot
    #      (PX4 OFFBOARD = 6 << 16 = 0x60000; AUTO.LOITER = 4 << 16 | 3 << 24).
    ap = _autopilot(flavor)
    ap.run_for(0.5)  # booted: PX4's first HEARTBEAT comes with its boot (px4.Px4Startup)
    ap.mode = mode
    server = MavlinkServer(ap, LinkConfig(("127.0.0.1", 0), ()))
    packed = server._telemetry_message(HEARTBEAT).pack(mavlink.MAVLink(None, 1, 1))
    (hb,) = mavlink.MAVLink(None).parse_buffer(packed)
    assert mavutil.mode_string_v10(hb) == name
    if flavor == "px4" and mode is Mode.OFFBOARD:
        assert hb.custom_mode == 0x60000
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


# -- lockstep flight ---------------------------------------------------------------------

@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_lockstep_arm_takeoff_hold_land_autodisarm(flavor):
    # GIVEN a landed vehicle, estimator ready after 1 s
    ap = _autopilot(flavor)
    # t = 0: no position estimate; PX4 answers TEMPORARILY_REJECTED, ArduPilot FAILED with
    # "Arm: Need Position Estimate" (measured on ArduCopter SITL)
    refused = ap.arm()
    assert refused.result == (RESULT_TEMPORARILY_REJECTED if flavor == "px4" else 4)
    assert flavor == "px4" or refused.reason == "Arm: Need Position Estimate"
    ap.run_for(1.0)
    if flavor == "ardupilot":
        assert ap.takeoff(5.0).result == RESULT_DENIED  # disarmed
        assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED  # GUIDED
    assert ap.arm().result == RESULT_ACCEPTED
    # WHEN it takes off to 5 m (1.5 m/s climb: ~3.5 s), holds, then lands (the flavour's
    # default landing speed: PX4 MPC_LAND_SPEED 0.7 m/s, ArduPilot LAND_SPEED 50 cm/s)
    assert ap.command(22, (0, 0, 0, 0, 0, 0, 5.0)).result == RESULT_ACCEPTED
    ap.run_for(6.0)
    # THEN it holds 5 m within 0.2 m, in AUTO.LOITER (PX4) or still GUIDED (ArduPilot)
    assert ap.mode is (Mode.HOLD if flavor == "px4" else Mode.OFFBOARD)
    ap.run_for(2.0)
    assert abs(ap.plant.position_m[2] + 5.0) < 0.2
    assert math.hypot(*ap.plant.position_m[:2]) < 0.2
    assert ap.disarm().result == RESULT_DENIED  # in the air
    assert ap.command(21, (0,) * 7).result == RESULT_ACCEPTED
    assert ap.landed_state == 4  # MAV_LANDED_STATE_LANDING
    ap.run_for(5.0 / (0.7 if flavor == "px4" else 0.5) + 1.0)
    assert ap.plant.on_ground and ap.landed_state == 1
    ap.run_for(2.5)  # COM_DISARM_LAND 2 s (ArduPilot 1 s)
    assert not ap.armed
    assert any("Disarmed" in text for _, text in ap.status_texts)


@pytest.mark.parametrize(("flavor", "params"), [
    ("px4", {"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 1.0}),
    ("px4", {"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 0.0}),
    ("ardupilot", {"LAND_SPEED": 150})])
def test_lockstep_land_at_the_landing_speed_parameter(flavor, params):
    # GIVEN a vehicle holding 5 m up, its landing speed set to 1.5 m/s (and PX4's auto-disarm
    #       after landing to 1 s, or off)
    ap = _autopilot(flavor)
    ap.run_for(1.0)
    for name, value in params.items():
        assert ap.set_param(name, value)
    if flavor == "ardupilot":
        ap.set_mode(Mode.OFFBOARD)
    ap.arm()
    ap.command(22, (0, 0, 0, 0, 0, 0, 5.0))
    ap.run_for(8.0)
    # WHEN it is told to land
    assert ap.command(21, (0,) * 7).result == RESULT_ACCEPTED
    ap.run_for(2.0)
    # THEN it descends at 1.5 m/s (2 s: 3 m down, less the ramp into the descent) ...
    assert ap.plant.position_m[2] == pytest.approx(-2.0, abs=0.35)
    ap.run_for(5.0 / 1.5 - 2.0 + 0.5)
    assert ap.plant.on_ground
    # ... and disarms after the delay PX4's COM_DISARM_LAND says (ArduPilot: 1 s), or never
    ap.run_for(1.6)
    assert ap.armed is (params.get("COM_DISARM_LAND") == 0.0)


@pytest.mark.parametrize(("params", "nine_to_five_s"), [
    # PX4's defaults: MPC_Z_VEL_MAX_DN 1.5 m/s at MPC_LAND_ALT1 10 m, slowing linearly to
    # MPC_LAND_SPEED 0.7 m/s at MPC_LAND_ALT2 5 m: dh/dt = -(0.7 + 0.16 (h - 5)), so from 9
    # to 5 m ln(1.34 / 0.7) / 0.16 = 4.06 s (0.7 m/s throughout: 5.7 s)
    ({}, 5.0 / 0.8 * math.log(1.34 / 0.7)),
    # make test-px4's quicker landing: 3 m/s down to 4 m (1.33 s; 2.67 s if MPC_Z_VEL_MAX_DN
    # did not bound the plant's own position controller)
    ({"MPC_Z_VEL_MAX_DN": 3.0, "MPC_LAND_ALT1": 4.0, "MPC_LAND_ALT2": 1.5,
      "MPC_LAND_SPEED": 1.2}, 4.0 / 3.0)], ids=["defaults", "quick"])
def test_px4_land_slows_in_px4s_steps(params, nine_to_five_s):
    # GIVEN the PX4 flavour holding 10 m up
    ap = _autopilot("px4")
    ap.run_for(1.0)
    for name, value in params.items():
        assert ap.set_param(name, value)
    ap.arm()
    ap.command(22, (0, 0, 0, 0, 0, 0, 10.0))
    ap.run_for(12.0)
    # WHEN it is told to land
    assert ap.command(21, (0,) * 7).result == RESULT_ACCEPTED
    crossed: dict[float, float] = {}
    for k in range(30_000):
        ap.step()
        for h in (9.0, 5.0, 3.0):
            if h not in crossed and -ap.plant.position_m[2] <= h:
                crossed[h] = k * 0.001
        if ap.plant.on_ground:
            break
    # THEN it descends as FlightTaskAuto's landing does (within 10 %: the position
    # controller's lag as the descent starts), MPC_LAND_SPEED below MPC_LAND_ALT2
    assert crossed[5.0] - crossed[9.0] == pytest.approx(nine_to_five_s, rel=0.1)
    if not params:
        assert crossed[3.0] - crossed[5.0] == pytest.approx(2.0 / 0.7, rel=0.05)


def test_lockstep_offboard_entry_rule_and_loss_failsafe():
    # GIVEN a PX4 vehicle without a setpoint stream, booted, armed in its AUTO.LOITER
    ap = _autopilot("px4")
    ap.run_for(1.0)
    assert ap.arm().result == RESULT_ACCEPTED
    # THEN OFFBOARD is refused while armed (UserModeIntention::change: armed, only a mode
    # that can run; offboardCheck.cpp: no offboard_control_mode newer than COM_OF_LOSS_T)
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED
    # a setpoint without thrust (bit 64) is no offboard signal (PX4 PR 27627)
    assert not ap.set_attitude_target(128 | 64, (0.0, 0.0, 0.0), 0.5)
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED
    # one setpoint that ages past COM_OF_LOSS_T (1 s) is no signal either
    assert ap.set_attitude_target(128, (0.0, 0.0, 0.0), 0.0)
    ap.run_for(1.1)
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_TEMPORARILY_REJECTED
    assert ap.disarm().result == RESULT_ACCEPTED
    # WHEN one fresh setpoint exists (no minimum history: MAVSDK's examples call
    # offboard.start() right after the first set_attitude_rate): accepted; armed, hover
    # thrust climbs it off
    _offboard_climb(ap)
    assert ap.system_status == 4  # MAV_STATE_ACTIVE
    # WHEN the stream stops: after COM_OF_LOSS_T (1 s) it leaves offboard to POSCTL
    # (COM_OBL_RC_ACT 0) and holds, airborne, in failsafe: HEARTBEAT CRITICAL (5) armed
    # (HEARTBEAT.hpp; measured on PX4 SITL after an offboard loss)
    ap.run_for(0.9)
    assert ap.mode is Mode.OFFBOARD
    ap.run_for(0.2)
    assert ap.mode is Mode.POSCTL and ap.armed and ap.system_status == 5
    z_loss = ap.plant.position_m[2]
    ap.run_for(4.0)
    assert abs(ap.plant.position_m[2] - z_loss) < 1.5 and abs(ap.plant.velocity_m_s[2]) < 0.3
    # WHEN a mode is asked for THEN the failsafe ends: ACTIVE again
    assert ap.set_mode(Mode.HOLD).result == RESULT_ACCEPTED
    assert ap.system_status == 4


def test_lockstep_offboard_is_taken_disarmed_and_arming_then_needs_the_signal():
    # GIVEN a booted PX4 vehicle, disarmed, no setpoints
    ap = _autopilot("px4")
    ap.run_for(1.0)
    assert ap.system_status == 3  # STANDBY: it could arm in AUTO.LOITER
    # WHEN OFFBOARD is asked for THEN it is taken (UserModeIntention::change: "Always allow
    # mode change while disarmed"; measured: ACK 0 with no setpoint), but PX4 cannot arm
    # there: HEARTBEAT UNINIT (0) and the arm refused as Commander::arm refuses it
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    assert ap.mode is Mode.OFFBOARD and ap.system_status == 0
    refused = ap.arm()
    assert refused.result == RESULT_TEMPORARILY_REJECTED
    assert refused.reason == "Arming denied: Resolve system health failures first"
    # WHEN a setpoint arrives THEN the checks pass (STANDBY) and it arms
    assert ap.set_attitude_target(128, (0.0, 0.0, 0.0), 0.0)
    assert ap.system_status == 3
    assert ap.arm().result == RESULT_ACCEPTED


def test_lockstep_loss_action_land_from_param():
    # GIVEN PX4 with COM_OBL_RC_ACT 4 (land) and COM_OF_LOSS_T 0.5 s, airborne in offboard
    ap = _autopilot("px4")
    ap.run_for(1.0)
    assert ap.set_param("COM_OBL_RC_ACT", 4)  # land
    assert ap.set_param("COM_OF_LOSS_T", 0.5)
    _offboard_climb(ap)
    # WHEN the stream stops: offboard until COM_OF_LOSS_T, then LAND, still armed, descending
    ap.run_for(0.4)
    assert ap.mode is Mode.OFFBOARD
    ap.run_for(0.2)
    assert ap.mode is Mode.LAND and ap.armed
    ap.run_for(2.0)
    assert ap.plant.velocity_m_s[2] > 0.3  # NED: down


# -- UDP harness ----------------------------------------------------------------------------

class Harness:
    """The server on its own event loop thread; a blocking pymavlink client socket."""

    def __init__(self, flavor: str = "px4", speed: float = 1.0) -> None:
        self.ap = _autopilot(flavor)
        self.server = MavlinkServer(self.ap, LinkConfig(("127.0.0.1", 0), ()), speed)
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        assert self._ready.wait(WAIT_S)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # ~300 telemetry datagrams/s arrive: a large buffer keeps replies from being
        # dropped while a test is busy sending
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.backlog: list = []
        self.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))  # GCS: learn the peer

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = asyncio.Event()
        self.address = self._loop.run_until_complete(self.server.start())
        self._ready.set()
        self._loop.run_until_complete(self.server.run(self._stop))
        self.server.close()
        self._loop.close()

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(WAIT_S)
        self.sock.close()

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.address)

    def drain(self) -> None:
        """Read what has arrived without waiting, keeping the replies in the backlog."""
        self.sock.setblocking(False)
        parser = mavlink.MAVLink(None)
        try:
            while True:
                for m in parser.parse_buffer(self.sock.recv(65535)) or []:
                    if m.get_type() in _REPLIES:
                        self.backlog.append(m)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.2)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def wait_for(self, kind: str, pred=lambda m: True, timeout_s: float = WAIT_S):
        for m in self.backlog:
            if m.get_type() == kind and pred(m):
                self.backlog.remove(m)
                return m
        deadline = time.monotonic() + timeout_s
        parser = mavlink.MAVLink(None)
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == kind and pred(m):
                    return m
                if m.get_type() in _REPLIES:  # keep replies for a later wait_for
                    self.backlog.append(m)
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float, timeout_s: float = WAIT_S) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
        ack = self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s)
        return ack.result


@pytest.fixture
def px4():
    h = Harness("px4")
    yield h
    h.close()


def test_udp_heartbeat_flavour_and_mode_names():
    # PX4 SITL boots in AUTO.LOITER (measured: the first HEARTBEAT's custom_mode 0x3040000)
    for flavor, autopilot, name in (("px4", mavlink.MAV_AUTOPILOT_PX4, "LOITER"),
                                    ("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     "STABILIZE")):
        h = Harness(flavor)
        try:
            hb = h.wait_for("HEARTBEAT")
            assert hb.autopilot == autopilot and hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert mavutil.mode_string_v10(hb) == name
            assert hb.get_srcSystem() == 1
        finally:
            h.close()


def test_udp_arm_takeoff_hold_land_autodisarm():
    # speed x5: ~15 s of simulated flight in ~3 s of wall time
    h = Harness("px4", speed=5.0)
    try:
        h.wait_for("HEARTBEAT", lambda m: h.ap.t_s > 0.6)
        assert h.command(400, 1) == RESULT_ACCEPTED
        h.wait_for("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert h.command(22, 0, 0, 0, math.nan, 0, 0, 5.0) == RESULT_ACCEPTED
        h.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER", 4.0)
        # the built-in controller overshoots the takeoff altitude by up to ~0.3 m for
        # ~1.5 s after "Takeoff complete": read the hold once it has settled
        t_hold = h.ap.t_s
        pos = h.wait_for("LOCAL_POSITION_NED", lambda m: h.ap.t_s > t_hold + 2.5)
        assert abs(pos.z + 5.0) < 0.3
        assert h.command(21) == RESULT_ACCEPTED
        state = h.wait_for("EXTENDED_SYS_STATE", lambda m: m.landed_state == 1, 5.0)
        assert state.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        h.wait_for("HEARTBEAT",
                   lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 3.0)
        assert not h.ap.armed
        h.wait_for("STATUSTEXT", lambda m: "Disarmed" in m.text, 2.0)
    finally:
        h.close()


def test_udp_param_read_and_set_change_value(px4):
    # PARAM_REQUEST_LIST lists the PX4 table
    px4.send(mavlink.MAVLink_param_request_list_message(1, 1))
    names = set()
    deadline = time.monotonic() + WAIT_S
    while len(names) < 5 and time.monotonic() < deadline:
        names.add(px4.wait_for("PARAM_VALUE").param_id)
    assert {"MPC_THR_HOVER", "THR_MDL_FAC", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"} <= names
    # READ by name, SET a float, READ back
    px4.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MPC_THR_HOVER", -1))
    v = px4.wait_for("PARAM_VALUE", lambda m: m.param_id == "MPC_THR_HOVER")
    assert v.param_value == pytest.approx(VEHICLE.hover_thrust_linear, abs=1e-3)
    px4.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.55, 9))
    v = px4.wait_for("PARAM_VALUE", lambda m: m.param_id == "MPC_THR_HOVER")
    assert v.param_value == pytest.approx(0.55)
    assert px4.ap.params["MPC_THR_HOVER"] == pytest.approx(0.55)
    assert px4.ap._pos_ctrl.hover == pytest.approx(0.55)
    # INT32 the PX4 way: the int's bytes in the float field
    as_float = struct.unpack("<f", struct.pack("<i", 4))[0]
    px4.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", as_float, 6))
    v = px4.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", v.param_value))[0] == 4
    assert px4.ap.params["COM_OBL_RC_ACT"] == 4
    # out of range is clamped (and said so), NaN is refused
    px4.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 100.0, 9))
    assert px4.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T").param_value \
        == 60.0
    px4.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", math.nan, 9))
    assert px4.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T").param_value \
        == 60.0


def test_udp_ardupilot_params_are_c_cast():
    h = Harness("ardupilot")
    try:
        h.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, 6))
        v = h.wait_for("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS")
        assert v.param_value == 8.0 and h.ap.params["GUID_OPTIONS"] == 8
        h.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", 4))  # by index
        assert h.wait_for("PARAM_VALUE").param_id == "ANGLE_MAX"
    finally:
        h.close()


def test_udp_offboard_refused_without_setpoint_then_accepted(px4):
    px4.wait_for("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_STANDBY)
    # GIVEN an armed vehicle (in its AUTO.LOITER, on the ground)
    assert px4.command(400, 1) == RESULT_ACCEPTED
    # WHEN OFFBOARD is requested with no setpoints: refused (armed: only a mode that can run)
    assert px4.command(176, 1, 6, 0) == RESULT_TEMPORARILY_REJECTED
    px4.wait_for("STATUSTEXT", lambda m: "Offboard" in m.text)
    # WHEN one SET_ATTITUDE_TARGET (rates + thrust, type_mask 128) has arrived
    px4.send(mavlink.MAVLink_set_attitude_target_message(
        0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0))
    # (the plant reads it within a step; waiting for its next 1 Hz HEARTBEAT instead let
    # the setpoint age past COM_OF_LOSS_T's 1 s on a loaded machine: refused, seen in CI)
    time.sleep(0.1)
    # THEN OFFBOARD is accepted and, while setpoints go on, the HEARTBEAT says so
    assert px4.command(176, 1, 6, 0) == RESULT_ACCEPTED
    deadline = time.monotonic() + 5.0
    while True:
        px4.send(mavlink.MAVLink_set_attitude_target_message(
            0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0))
        try:
            hb = px4.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "OFFBOARD",
                              0.05)
            break
        except AssertionError:
            assert time.monotonic() < deadline, "no OFFBOARD HEARTBEAT within 5 s"
    assert hb.custom_mode == 6 << 16
    # and with the stream stopped it falls back to POSCTL after COM_OF_LOSS_T
    px4.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "POSCTL", 3.0)


def test_udp_unknown_command_unsupported_and_message_interval(px4):
    assert px4.command(31000) == RESULT_UNSUPPORTED
    # HIGHRES_IMU at 200 Hz on this link: ~100 in 0.5 s (default 50 Hz would give ~25)
    assert px4.command(511, 105, 5000) == RESULT_ACCEPTED
    px4.wait_for("HIGHRES_IMU")
    t0 = px4.ap.t_s
    n = 0
    while px4.ap.t_s - t0 < 0.5:
        px4.wait_for("HIGHRES_IMU")
        n += 1
    assert n > 60
    assert px4.command(511, 105, -1) == RESULT_ACCEPTED
    assert px4.command(520) == RESULT_ACCEPTED  # AUTOPILOT_VERSION follows
    av = px4.wait_for("AUTOPILOT_VERSION")
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_udp_malformed_datagrams_counted_and_ignored(px4):
    px4.wait_for("HEARTBEAT")
    mode, armed = px4.ap.mode, px4.ap.armed
    good = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(px4.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    before = px4.server.stats.bad_data
    rng = __import__("random").Random(0)
    for _ in range(20):
        px4.send_raw(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))))
    px4.send_raw(bytes(bad_crc))
    px4.send_raw(good[: len(good) // 2])  # truncated frame
    px4.send_raw(os.urandom(0))
    # NaN fields in a decodable message: rejected, not applied
    px4.send(mavlink.MAVLink_set_attitude_target_message(
        0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], math.nan, 0.0, 0.0, 0.5))
    # a valid command afterwards still works: the parser recovered
    assert px4.command(31000) == RESULT_UNSUPPORTED
    assert px4.server.stats.bad_data > before
    assert px4.server.stats.rejected >= 1
    assert px4.ap.mode is mode and px4.ap.armed is armed
    assert px4.ap._attitude_sp is None


def test_parse_endpoints_and_cli_rejects_bad_url(capsys):
    cfg = parse_endpoints(["udpin://127.0.0.1:0", "udpout://127.0.0.1:14999"])
    assert cfg.bind == ("127.0.0.1", 0) and cfg.peers == (("127.0.0.1", 14999),)
    assert parse_endpoints([]).peers == (("127.0.0.1", 14540), ("127.0.0.1", 14550))
    assert cli_main(["--mavlink", "tcpx://x:1"]) == 2  # tcp:// and tcpin:// are links now
    assert "udpin" in capsys.readouterr().err


# -- ArduPilot GUIDED rates -------------------------------------------------------------

def _guided_stream(ap: Autopilot, duration_s: float, thrust: float, type_mask: int = 128,
                   hz: float = 50.0) -> None:
    every = int(round(1.0 / hz / 0.001))
    for k in range(int(round(duration_s / 0.001))):
        if k % every == 0:
            ap.set_attitude_target(type_mask, (0.0, 0.0, 0.0), thrust)
        ap.step()


def test_lockstep_ardupilot_guided_climb_rate_semantics_and_timeout():
    # GIVEN ArduPilot, armed in GUIDED (no stream needed to enter GUIDED, unlike PX4)
    ap = _autopilot("ardupilot")
    ap.run_for(1.0)
    assert not ap.set_attitude_target(128, (0.0, 0.0, 0.0), 0.75)  # not in GUIDED: ignored
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    assert ap.arm().result == RESULT_ACCEPTED
    # WHEN thrust 0.75 streams: climb rate (0.75 - 0.5) * 2 * WPNAV_SPEED_UP 2.5 = 1.25 m/s,
    #      and the positive climb rate takes off once the 2 s arming delay has passed
    _guided_stream(ap, ARMING_DELAY_S, 0.75)
    assert ap.plant.on_ground
    _guided_stream(ap, 3.0, 0.75)
    assert ap.airborne
    assert ap.plant.velocity_m_s[2] == pytest.approx(-1.25, abs=0.2)
    # WHEN thrust 0.5: hold altitude
    _guided_stream(ap, 2.0, 0.5)
    assert abs(ap.plant.velocity_m_s[2]) < 0.15
    z_hold = ap.plant.position_m[2]
    assert z_hold < -1.5
    # WHEN the stream stops: after GUID_TIMEOUT (3 s) level, zero rates, zero climb rate;
    #      still GUIDED and armed
    ap.run_for(4.0)
    assert ap.mode is Mode.OFFBOARD and ap.armed
    assert abs(ap.plant.position_m[2] - z_hold) < 0.5
    assert abs(ap.plant.velocity_m_s[2]) < 0.2
    q = ap.plant.attitude_q
    assert math.hypot(q[1], q[2]) < 0.05  # level
    # a mix of given and ignored rates re-initialises guided (position hold)
    assert not ap.set_attitude_target(128 | 1, (0.0, 0.0, 0.0), 0.5)
    assert ap._attitude_sp is None


def test_lockstep_ardupilot_guid_options_thrust_mode():
    # GIVEN GUID_OPTIONS bit 3 (8): the field is normalized thrust, not a climb rate
    ap = _autopilot("ardupilot")
    ap.run_for(1.0)
    assert ap.set_param("GUID_OPTIONS", 8)
    ap.set_mode(Mode.OFFBOARD)
    ap.arm()
    # WHEN thrust 0.5 streams (above the x390's linear hover thrust 0.28), after the 2 s
    # arming delay: it climbs and accelerates
    _guided_stream(ap, ARMING_DELAY_S + 1.0, 0.5)
    v1 = ap.plant.velocity_m_s[2]
    _guided_stream(ap, 1.0, 0.5)
    # THEN upward speed keeps growing (open-loop thrust), unlike the climb-rate meaning
    assert ap.plant.velocity_m_s[2] < v1 < -0.5


def test_lockstep_px4_offboard_position_targets_flown_by_builtin_controller():
    # GIVEN position-only targets (type_mask 3576: velocity, acceleration, yaw ignored)
    ap = _autopilot("px4")
    ap.run_for(1.0)

    def stream(target, duration_s):
        for k in range(int(round(duration_s / 0.001))):
            if k % 50 == 0:  # 20 Hz
                assert ap.set_position_target(3576, target, ZERO, ZERO, 0.0, 0.0)
            ap.step()

    ZERO = (0.0, 0.0, 0.0)
    # NaN in a used field is refused
    assert not ap.set_position_target(3576, (math.nan, 0.0, -3.0), ZERO, ZERO, 0.0, 0.0)
    stream((0.0, 0.0, -3.0), 1.2)  # proof of life (ground target: stays landed)
    assert not ap.airborne
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    assert ap.arm().result == RESULT_ACCEPTED
    # WHEN the stream continues: it takes off to 3 m, then flies 2 m north
    stream((0.0, 0.0, -3.0), 6.0)
    assert ap.plant.position_m[2] == pytest.approx(-3.0, abs=0.2)
    stream((2.0, 0.0, -3.0), 4.0)
    x, y, z = ap.plant.position_m
    assert x == pytest.approx(2.0, abs=0.2) and abs(y) < 0.2 and z == pytest.approx(-3.0, abs=0.2)


def test_udp_request_home_position_and_global_position(px4):
    # HOME_POSITION on request, once PX4 has its home (booted: the HEARTBEAT says STANDBY):
    # the stated origin (PX4 SITL's default place, 0 m AMSL)
    px4.wait_for("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_STANDBY)
    assert px4.command(512, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == RESULT_ACCEPTED
    home = px4.wait_for("HOME_POSITION")
    assert home.latitude == 473977420 and home.longitude == 85455940 and home.altitude == 0
    gp = px4.wait_for("GLOBAL_POSITION_INT")
    assert abs(gp.lat - home.latitude) < 10 and abs(gp.relative_alt) < 200  # mm, landed


def test_cli_prints_endpoints_and_exits_cleanly_on_sigint():
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_plant.cli", "--speed", "4", "--status-period", "1",
         "--mavlink", "udpin://127.0.0.1:0", "--mavlink", "udpout://127.0.0.1:9"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(15.0, proc.kill)  # bounds the blocking readline()s
    watchdog.start()
    try:
        first = proc.stdout.readline()
        assert "listening on udp 127.0.0.1:" in first and "sending to 127.0.0.1:9" in first
        status = proc.stdout.readline()
        assert "mode=hold" in status and "disarmed" in status  # PX4 boots in AUTO.LOITER
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT_S)
    assert proc.returncode == 0, err
    assert "stopped" in out and "Traceback" not in err


# -- MAVSDK (in-process C++ library from the wheel) ---------------------------------------

def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavsdk_connect_arm_offboard_rates_climb_stop_hold_land_disarm():
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import AttitudeRate
    from mavsdk.plugins.telemetry import FlightMode

    port = _free_udp_port()
    ap = _autopilot("px4")
    server = MavlinkServer(ap, LinkConfig(("127.0.0.1", 0), (("127.0.0.1", port),)), 2.0)

    async def until(get, pred, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = await get()
            if pred(value):
                return value
            await asyncio.sleep(0.05)
        raise AssertionError(f"condition not met within {timeout_s} s (last {value})")

    async def scenario():
        stop = asyncio.Event()
        await server.start()
        runner = asyncio.create_task(server.run(stop))
        try:
            cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            async with Mavsdk(cfg) as mavsdk:
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
                system = await mavsdk.first_autopilot(timeout_s=WAIT_S)
                assert system is not None
                tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
                await until(tel.health, lambda h: h.is_armable and h.is_local_position_ok
                            and h.is_global_position_ok and h.is_home_position_ok, WAIT_S)
                await act.arm()
                # As MAVSDK's own offboard examples do: start() right after the first
                # setpoint (PX4's offboardCheck.cpp needs no stream history)
                await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.6))
                await off.start()
                await until(tel.position, lambda p: p.relative_altitude_m > 2.0, WAIT_S)
                await off.stop()
                await until(tel.flight_mode, lambda m: m == FlightMode.HOLD, WAIT_S)
                await act.land()
                await until(tel.armed, lambda a: not a, 15.0)
        finally:
            stop.set()
            await runner
            server.close()

    asyncio.run(asyncio.wait_for(scenario(), 40.0))
    assert not ap.armed and ap.plant.on_ground
