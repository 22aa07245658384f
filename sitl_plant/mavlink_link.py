"""MAVLink endpoints of the emulated autopilot, like PX4 and ArduPilot SITL.

Transports are :mod:`offboard.mavlink` (asyncio, pymavlink's generated codec, never
``mavutil``). By default one UDP socket is bound (127.0.0.1:14580, PX4 SITL's local port
for the offboard link), sends to the configured peers (127.0.0.1:14540 for the offboard
API and 127.0.0.1:14550 for a ground station) and answers any peer that talks to it. More
links run at once from URLs: ``tcpin://127.0.0.1:5760`` is a TCP server like ArduPilot
SITL's first serial port (every client a peer), also ``udpin``, ``udpout``, ``tcp`` and
``serial``. Every peer is a link in the MAVLink sense, with its own parser, sequence
numbers, message intervals (MAV_CMD_SET_MESSAGE_INTERVAL applies to the link it arrived
on). The mission protocol is :class:`offboard.mission.protocol.MissionProtocol`, the
state machine the companion serves too, here for mission, fence and rally with its
deadlines in simulated time.

Time: :meth:`MavlinkServer.run` steps the :class:`~sitl_plant.autopilot.Autopilot` in
1 ms simulated steps against ``time.monotonic()`` deadlines (``speed`` simulated seconds
per wall second); every MAVLink timestamp, telemetry interval and time-out is simulated
time (SYSTEM_TIME's ``time_unix_usec`` is the wall clock at start plus simulated time).
With ``clock_skew`` s the time stamps (``time_boot_ms``, ``time_usec``, TIMESYNC) come
from an autopilot clock that runs ``(1 - s)`` times as fast as the simulation: PX4 SITL's
clock was measured 1.0-1.5 % slow against the host's monotonic clock (its lockstep loop
sleeps a little longer than its 4 ms step), so ``clock_skew=0.015`` lets a companion meet
that drift while the physics, the intervals and the time-outs stay in simulated time.

Scheduling: the autopilot's ``telemetry_stream_rule`` decides. ``"deadline"`` (ArduPilot):
each stream is due one interval after the last, checked on the autopilot's scheduler
tick. ``"px4"``: PX4's ``MavlinkStream::update`` (``src/modules/mavlink/mavlink_stream.cpp``)
on PX4 SITL's 4 ms lockstep tick: a stream is sent when its uORB topic has a new sample
(``Autopilot.telemetry_topics``: local position, odometry and global position come every
8 ms, so LOCAL_POSITION_NED asked at 250 Hz arrives at 125 Hz, as measured) and more than
its interval less 0.45 ms (30 % of the 1.5 ms main-loop delay) has passed since it was last
"sent"; that mark moves on by one interval while the gap is under 1.5 intervals, else to
now.

Lockstep (``lockstep_s``, off by default): while a companion streams setpoints
(SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED), simulated time runs at most
``lockstep_s`` past the last one received and then waits for the next, as PX4 SITL's
lockstep waits for its simulator: a companion that a busy computer delays gets the same
physics as on an idle one (the delay its setpoints see is bounded by ``lockstep_s``), the
whole simulation slowing down instead. The wait is bounded (:data:`LOCKSTEP_WAIT_S`):
a companion that stopped streaming, or paused for longer, finds the plant running on in
real time, telemetry arriving as from a real autopilot. For tests whose subject is not
timing; the ones about timing (watchdogs, late ticks, rates) run in real time.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.control.rotation import q_rotate_inv
from offboard.mavlink import Link, Peer, Scheme, SigningConfig, UdpLink, open_link, parse_url
from offboard.mission.protocol import MissionProtocol, MissionResult, ProtocolConfig
from sitl_plant.autopilot import (
    HOME_ALT_AMSL_M,
    PLANT_DT_S,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_FAILED,
    RESULT_TEMPORARILY_REJECTED,
    RESULT_UNSUPPORTED,
    Autopilot,
    Flavor,
)

Address = tuple[str, int]

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
BATTERY_STATUS = mavlink.MAVLINK_MSG_ID_BATTERY_STATUS
VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
POSITION_TARGET_LOCAL_NED = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
EKF_STATUS_REPORT = mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
ESTIMATOR_STATUS = mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
TIMESYNC = mavlink.MAVLINK_MSG_ID_TIMESYNC
STREAMABLE = (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, ATTITUDE_QUATERNION,
              LOCAL_POSITION_NED, HIGHRES_IMU, ODOMETRY, ATTITUDE, GLOBAL_POSITION_INT,
              GPS_RAW_INT, HOME_POSITION, BATTERY_STATUS, VFR_HUD, SYSTEM_TIME,
              ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED, GPS_GLOBAL_ORIGIN, EKF_STATUS_REPORT,
              ESTIMATOR_STATUS, TIMESYNC)
_NAMES = {msg_id: mavlink.mavlink_map[msg_id].msgname for msg_id in STREAMABLE}
PX4_MARGIN_S = 0.00045
"""MavlinkStream::update sends when more than the interval less 30 % of the main loop's
delay has passed: ``_main_loop_delay`` is 1500 us at PX4 SITL's 4 MB/s onboard link
(``mavlink_main.cpp``: MAIN_LOOP_DELAY * 1000 / datarate, at least MAVLINK_MIN_INTERVAL)."""

ORIGIN_LAT_DEG = 47.397742
ORIGIN_LON_DEG = 8.545594
"""The stated geodetic origin (home, NED origin): PX4 SITL's default location, at
``HOME_ALT_AMSL_M`` (0 m) AMSL. NED -> geodetic by a flat-earth tangent plane."""
EARTH_RADIUS_M = 6378137.0
MAX_RATE_HZ = 250.0  # fastest telemetry stream (the plant steps at 1 kHz)

# PX4 streams its "onboard" set by default (rates in Hz): the ones this plant has, from
# mavlink_main.cpp configure_streams_to_default, MAVLINK_MODE_ONBOARD (HEARTBEAT and
# STATUSTEXT on every link), as measured on PX4 SITL's offboard link (Dec 2026, 19 s at
# rest: ATTITUDE 99.0, HIGHRES_IMU / ATTITUDE_QUATERNION / GLOBAL_POSITION_INT 49.5,
# LOCAL_POSITION_NED / ODOMETRY 29.7, TIMESYNC / ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED
# / VFR_HUD 9.9, GPS_RAW_INT 7.9 (unlimited: every GPS sample), SYS_STATUS /
# EXTENDED_SYS_STATE 4.9, HEARTBEAT / ESTIMATOR_STATUS / GPS_GLOBAL_ORIGIN / SYSTEM_TIME 1.0,
# HOME_POSITION / BATTERY_STATUS 0.5 Hz; also ALTITUDE, DISTANCE_SENSOR, SERVO_OUTPUT_RAW,
# PING, SCALED_PRESSURE, VIBRATION, OPEN_DRONE_ID_*, EVENT and CURRENT_MODE, which the plant
# does not send). ArduPilot SITL streams nothing but HEARTBEAT until a client asks
# (PROTOCOL_NOTES: "telemetry is not streamed until rates are requested").
DEFAULT_RATES_HZ: dict[Flavor, dict[int, float]] = {
    Flavor.PX4: {HEARTBEAT: 1.0, TIMESYNC: 10.0, HIGHRES_IMU: 50.0, LOCAL_POSITION_NED: 30.0,
                 ATTITUDE: 100.0, ODOMETRY: 30.0, ATTITUDE_QUATERNION: 50.0,
                 ATTITUDE_TARGET: 10.0, BATTERY_STATUS: 0.5, ESTIMATOR_STATUS: 1.0,
                 EXTENDED_SYS_STATE: 5.0, GLOBAL_POSITION_INT: 50.0, GPS_GLOBAL_ORIGIN: 1.0,
                 GPS_RAW_INT: 250.0, HOME_POSITION: 0.5, POSITION_TARGET_LOCAL_NED: 10.0,
                 SYS_STATUS: 5.0, SYSTEM_TIME: 1.0, VFR_HUD: 10.0},
    Flavor.ARDUPILOT: {HEARTBEAT: 1.0},
}

LOCKSTEP_WAIT_S = 0.04
"""Wall seconds a lockstep plant waits for a setpoint past ``lockstep_s`` before it runs on
in real time (until the next setpoint): it sends no telemetry meanwhile, and the
companion's stale-telemetry watchdog is 0.1 s."""

# command -> how many leading params must be finite (the rest: NaN -> 0, param7 kept)
_REQUIRED_PARAMS = {mavlink.MAV_CMD_DO_SET_MODE: 2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM: 1,
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: 2, mavlink.MAV_CMD_REQUEST_MESSAGE: 1}

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
)
_IMU_UPDATED = (  # HIGHRES_IMU fields_updated: accelerometer and gyro
    mavlink.HIGHRES_IMU_UPDATED_XACC | mavlink.HIGHRES_IMU_UPDATED_YACC
    | mavlink.HIGHRES_IMU_UPDATED_ZACC | mavlink.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink.HIGHRES_IMU_UPDATED_YGYRO | mavlink.HIGHRES_IMU_UPDATED_ZGYRO)


@dataclass(frozen=True)
class LinkConfig:
    """Where the server listens and whom it talks to unasked; ids of this vehicle.

    ``bind``/``peers``: the PX4-SITL-like UDP socket (``bind=None``: none). ``urls``: more
    links (``tcpin://``, ``udpin://``, ``udpout://``, ``tcp://``, ``serial://``).
    """

    bind: Address | None = ("127.0.0.1", 14580)
    peers: tuple[Address, ...] = (("127.0.0.1", 14540), ("127.0.0.1", 14550))
    system_id: int = 1
    component_id: int = 1
    urls: tuple[str, ...] = ()
    signing: SigningConfig | None = None  # MAVLink 2 signing on every link


def parse_endpoints(urls: list[str]) -> LinkConfig:
    """``--mavlink`` URLs to a :class:`LinkConfig`.

    ``udpin://HOST:PORT`` (or ``udp://``) is the UDP socket's bind address,
    ``udpout://HOST:PORT`` adds a peer to it; without a ``udpout`` the PX4 SITL peers 14540
    and 14550 are kept. ``tcpin://``, ``tcp://`` and ``serial://`` are links of their own.
    With no UDP URL at all (only TCP/serial) there is no UDP socket; with no URL at all
    the PX4 SITL defaults. Raises ``ValueError`` naming a bad URL.
    """
    bind: Address | None = LinkConfig.bind
    peers: list[Address] = []
    others: list[str] = []
    udp_seen = not urls
    for url in urls:
        u = parse_url(url)
        if u.scheme is Scheme.UDPOUT:
            peers.append(u.address)
            udp_seen = True
        elif u.scheme is Scheme.UDPIN:
            bind = u.address
            udp_seen = True
        else:
            others.append(url)
    if not udp_seen:
        return LinkConfig(None, (), urls=tuple(others))
    return LinkConfig(bind, tuple(peers) if peers else LinkConfig.peers, urls=tuple(others))


MISSION_TYPES = (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                 mavlink.MAV_MISSION_TYPE_RALLY)
MAX_MISSION_ITEMS = 500
MISSION_RETRY_S = 0.5  # simulated time before an item is requested again
MISSION_RETRIES = 5
MISSION_PROTOCOL = ProtocolConfig(frozenset(MISSION_TYPES), MAX_MISSION_ITEMS,
                                  MISSION_RETRY_S, MISSION_RETRIES,
                                  idle_item_result=MissionResult.DENIED)
"""The plant's mission service: an item outside an upload is answered DENIED (ArduPilot
answers MAV_MISSION_ERROR, PX4 nothing; kept as the plant always answered)."""


@dataclass
class PeerLink:
    """One peer (a link in the MAVLink sense): its telemetry schedule (simulated time);
    the transport peer owns parser and packer."""

    peer: Peer
    interval_s: dict[int, float]
    next_due_s: dict[int, float] = field(default_factory=dict)
    last_sent_s: dict[int, float] = field(default_factory=dict)  # PX4's rule: _last_sent

    @property
    def address(self):
        return self.peer.address

    def set_rate(self, msg_id: int, interval_s: float | None, now_s: float,
                 shared_phase: bool = False) -> None:
        """Stream ``msg_id`` every ``interval_s`` from ``now_s`` (None: stop); with
        ``shared_phase`` it joins the schedule of a stream of the same interval."""
        if interval_s is None:
            self.interval_s.pop(msg_id, None)
            self.next_due_s.pop(msg_id, None)
            self.last_sent_s.pop(msg_id, None)
            return
        self.interval_s.pop(msg_id, None)
        self.next_due_s.pop(msg_id, None)
        due = now_s
        if shared_phase:
            due = next((self.next_due_s[k] for k, v in self.interval_s.items()
                        if v == interval_s and k in self.next_due_s), now_s)
        self.interval_s[msg_id] = interval_s
        self.next_due_s[msg_id] = due


@dataclass(frozen=True)
class LinkStats:
    received: int = 0
    sent: int = 0
    bad_data: int = 0  # bad CRC, bad signature, garbage, unknown ids, truncated frames
    rejected: int = 0  # decoded but not usable (NaN fields, wrong target, unsupported)
    overruns: int = 0  # times the scheduler fell > 0.2 s (wall) behind and skipped ahead
    lockstep_waits: int = 0  # times simulated time waited for a setpoint (lockstep)
    lockstep_wait_s: float = 0.0  # wall seconds of those waits
    lockstep_timeouts: int = 0  # waits that ran out (LOCKSTEP_WAIT_S): on in real time


class MavlinkServer:
    """The autopilot's MAVLink endpoints (see the module docstring)."""

    def __init__(self, autopilot: Autopilot, config: LinkConfig | None = None,
                 speed: float = 1.0, clock_skew: float = 0.0,
                 lockstep_s: float | None = None) -> None:
        if not 0.0 < speed <= 1000.0:
            raise ValueError(f"speed = {speed} is out of range (0 .. 1000)")
        if lockstep_s is not None and not 0.001 <= lockstep_s <= 1.0:
            raise ValueError(f"lockstep_s = {lockstep_s} is out of range (0.001 .. 1)")
        if not -0.5 <= clock_skew <= 0.5:
            raise ValueError(f"clock_skew = {clock_skew} is out of range (-0.5 .. 0.5)")
        self.ap = autopilot
        self.config = config or LinkConfig()
        self.speed = speed
        self.clock_skew = clock_skew
        self._clock_rate = 1.0 - clock_skew  # autopilot clock seconds per simulated second
        self.transports: list[Link] = []
        self.links: dict[Peer, PeerLink] = {}
        # mission, fence and rally as uploaded (stored, not flown: MISSION mode holds)
        self.mission_protocol = MissionProtocol(self._send_to, lambda: self.ap.t_s,
                                                MISSION_PROTOCOL)
        self.rejected = 0
        self.overruns = 0
        self.lockstep_s = lockstep_s
        self.lockstep_waits = 0
        self.lockstep_wait_s = 0.0
        self.lockstep_timeouts = 0
        self._setpoint_sim_s: float | None = None  # when the last setpoint came (simulated)
        self._lock_released = False  # a wait ran out: real time until the next setpoint
        self._setpoint_came = asyncio.Event()
        self._mav = mavlink.MAVLink(None, self.config.system_id, self.config.component_id)
        self._autopilot_type = (mavlink.MAV_AUTOPILOT_PX4 if autopilot.flavor is Flavor.PX4
                                else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        self._next_due_min = 0.0
        self._next_tick_s = 0.0
        self._send_rank = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}"): i
                           for i, name in enumerate(autopilot.telemetry_send_order)}
        self._px4_rule = autopilot.telemetry_stream_rule == "px4"
        tick = autopilot.telemetry_tick_s
        # msg_id -> (topic period, phase) in scheduler ticks (the others update every tick)
        self._topics = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
                        (round(period / tick), round(phase / tick))
                        for name, (period, phase) in autopilot.telemetry_topics.items()}
        self._origin_sent = False
        self._after_ack: list = []
        self._unix_at_zero_s = time.time() - autopilot.t_s  # SYSTEM_TIME's wall clock
        self._encoders: dict[int, Callable[[], object]] = {
            HEARTBEAT: self._heartbeat, SYS_STATUS: self._sys_status,
            EXTENDED_SYS_STATE: self._extended_sys_state,
            ATTITUDE_QUATERNION: self._attitude_quaternion,
            LOCAL_POSITION_NED: self._local_position_ned, HIGHRES_IMU: self._highres_imu,
            ODOMETRY: self._odometry, ATTITUDE: self._attitude,
            GLOBAL_POSITION_INT: self._global_position_int, GPS_RAW_INT: self._gps_raw_int,
            HOME_POSITION: self._home_position, BATTERY_STATUS: self._battery_status,
            VFR_HUD: self._vfr_hud, SYSTEM_TIME: self._system_time,
            ATTITUDE_TARGET: self._attitude_target,
            POSITION_TARGET_LOCAL_NED: self._position_target_local_ned,
            GPS_GLOBAL_ORIGIN: self._gps_global_origin, EKF_STATUS_REPORT: self._ekf_status_report,
            ESTIMATOR_STATUS: self._estimator_status, TIMESYNC: self._timesync_request,
        }
        assert set(self._encoders) == set(STREAMABLE)

    @property
    def stats(self) -> LinkStats:
        """A snapshot: traffic summed over every transport, plus the server's counts."""
        rx = tx = bad = 0
        for t in self.transports:
            c = t.counters
            rx, tx, bad = rx + c.msgs_rx, tx + c.msgs_tx, bad + c.errors
        return LinkStats(rx, tx, bad, self.rejected, self.overruns, self.lockstep_waits,
                         self.lockstep_wait_s, self.lockstep_timeouts)

    # -- lifecycle -------------------------------------------------------------------------

    async def start(self) -> Address | None:
        """Open every link; returns the UDP socket's bound address (port 0 picks a free
        port), or with no UDP socket the first link's local address."""
        cfg = self.config
        ids = {"system_id": cfg.system_id, "component_id": cfg.component_id,
               "on_message": self._on_message, "on_peer": self._on_peer,
               "on_peer_lost": self._on_peer_lost, "signing": cfg.signing}
        try:
            if cfg.bind is not None:
                udp = UdpLink(f"udpin://{cfg.bind[0]}:{cfg.bind[1]}", cfg.bind, cfg.peers,
                              **ids)
                await udp.start()
                self.transports.append(udp)
            for url in cfg.urls:
                self.transports.append(await open_link(url, **ids))
        except BaseException:
            self.close()
            raise
        return self.transports[0].local_address if self.transports else None

    @property
    def endpoints(self) -> list[tuple[str, Address | None]]:
        """(URL, local address) of every open link, for the start-up line."""
        return [(t.url, t.local_address) for t in self.transports]

    def close(self) -> None:
        for t in self.transports:
            t.close()

    async def run(self, stop: asyncio.Event,
                  on_second: Callable[[MavlinkServer], None] | None = None) -> None:
        """Step the autopilot in real time x ``speed`` until ``stop`` is set."""
        wall_step = PLANT_DT_S / self.speed
        max_batch = max(1, int(0.2 / wall_step))
        t0 = time.monotonic()
        done = 0
        next_report = self.ap.t_s + 1.0
        while not stop.is_set():
            due = int((time.monotonic() - t0) / wall_step)
            if due - done > max_batch:  # cannot keep up: run late rather than spiral
                self.overruns += 1
                t0 += (due - done - max_batch) * wall_step
                due = done + max_batch
            held = False
            while done < due:
                if self._lockstep_holds():
                    held = True
                    break
                self.step()
                done += 1
            if held:
                await self._wait_for_setpoint()
                t0 = time.monotonic() - done * wall_step  # simulated time waited
                continue
            self._drain_status_texts()
            self._announce_origin()
            self.mission_protocol.poll()
            if on_second is not None and self.ap.t_s >= next_report:
                next_report += 1.0
                on_second(self)
            # Wake every ~2 ms of wall time, scheduled against the deadline, not a sum.
            deadline = t0 + (done + max(1, int(0.002 / wall_step))) * wall_step
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))

    def _lockstep_holds(self) -> bool:
        """Lockstep: simulated time is ``lockstep_s`` past the last setpoint and waits."""
        return (self.lockstep_s is not None and self._setpoint_sim_s is not None
                and not self._lock_released
                and self.ap.t_s - self._setpoint_sim_s >= self.lockstep_s)

    async def _wait_for_setpoint(self) -> None:
        self._setpoint_came.clear()  # (no message is handled between the check and here)
        self.lockstep_waits += 1
        t = time.monotonic()
        try:
            await asyncio.wait_for(self._setpoint_came.wait(), LOCKSTEP_WAIT_S)
        except TimeoutError:
            self.lockstep_timeouts += 1
            self._lock_released = True
        self.lockstep_wait_s += time.monotonic() - t

    def _setpoint_received(self) -> None:
        self._setpoint_sim_s = self.ap.t_s
        self._lock_released = False
        self._setpoint_came.set()

    def step(self) -> None:
        """One autopilot step (1 ms simulated) and, on the autopilot's scheduler tick, the
        telemetry that is due: what :meth:`run` does per step (lockstep use: tests)."""
        self.ap.step()
        if self.ap.t_s >= self._next_tick_s:
            self._next_tick_s = self._tick_after(self.ap.t_s)
            if self.ap.t_s >= self._next_due_min:
                self._send_telemetry()

    # -- peers -------------------------------------------------------------------------------

    def _on_peer(self, peer: Peer) -> None:
        now = self.ap.t_s
        link = PeerLink(peer, {k: 1.0 / v for k, v in DEFAULT_RATES_HZ[self.ap.flavor].items()})
        link.next_due_s = {k: now for k in link.interval_s}  # deadline rule; PX4's: never sent
        self.links[peer] = link
        self._next_due_min = now

    def _on_peer_lost(self, peer: Peer) -> None:
        link = self.links.pop(peer, None)
        if link is not None:
            self.mission_protocol.drop_peer(link)

    # -- receive ---------------------------------------------------------------------------

    def _on_message(self, msg, peer: Peer) -> None:
        link = self.links.get(peer)
        if link is None:
            return
        try:
            self._handle(link, msg)
        except (ValueError, OverflowError, struct.error, TypeError):
            self.rejected += 1

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.config.system_id)

    def _handle(self, link: PeerLink, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return
        if not self._for_us(msg):
            self.rejected += 1
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                          msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                          float(msg.y), msg.z)
            self._after_ack.clear()
            result = self._command(link, msg.command, params)
            self._ack(link, msg, msg.command, result)
            for reply in self._after_ack:  # requested messages follow the ACK, as in PX4
                self._send(link, reply)
            self._after_ack.clear()
        elif kind == "SET_MODE":
            # PX4 turns SET_MODE into a vehicle_command DO_SET_MODE (param1 base_mode,
            # param2/3 main/sub mode, from_external) that commander acks as such
            # (mavlink_receiver.cpp handle_message_set_mode): COMMAND_ACK command 176
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = self.ap.set_custom_mode(msg.custom_mode).result
            else:
                result = RESULT_UNSUPPORTED
            self._ack(link, msg, mavlink.MAV_CMD_DO_SET_MODE, result)
        elif kind == "SET_ATTITUDE_TARGET":
            self._setpoint_received()
            rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
            if not self.ap.set_attitude_target(msg.type_mask, rates, msg.thrust,
                                               q=tuple(msg.q)):
                self.rejected += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint_received()
            if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or not \
                    self.ap.set_position_target(
                        msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                        (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate):
                self.rejected += 1
        elif kind == "TIMESYNC":
            self._timesync(link, msg)
        elif kind.startswith("MISSION_"):
            if not self.mission_protocol.handle(msg, link):
                self.rejected += 1  # e.g. MISSION_SET_CURRENT: not served here
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self.ap.params)):
                self._send_param(link, index)
        elif kind == "PARAM_REQUEST_READ":
            names = list(self.ap.params)
            index = msg.param_index if msg.param_index >= 0 else (
                names.index(msg.param_id) if msg.param_id in names else -1)
            if 0 <= index < len(names):
                self._send_param(link, index)
            else:
                self.rejected += 1
        elif kind == "PARAM_SET":
            names = list(self.ap.params)
            spec = self.ap.param_spec(msg.param_id)
            if spec is None:
                self.rejected += 1
                return
            value = self._decode_param(msg.param_value, spec.is_int)
            if not self.ap.set_param(msg.param_id, value):
                self.rejected += 1
            self._send_param(link, names.index(msg.param_id))
        else:
            self.rejected += 1  # understood by the codec, not by this autopilot

    def _ack(self, link: PeerLink, msg, command: int, result: int) -> None:
        self._send(link, mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _timesync(self, link: PeerLink, msg) -> None:
        """MAVLink TIMESYNC: a request has tc1 = 0; answer tc1 = our time [ns] with the
        request's ts1 echoed (PX4 ``Timesync::handle_message``, lib/timesync); a tc1 != 0
        is an answer to a request of ours, which we never send."""
        if msg.tc1 != 0:
            return
        now_ns = int(round(self.ap.t_s * self._clock_rate * 1e9))
        self._send(link, mavlink.MAVLink_timesync_message(now_ns, msg.ts1))

    def _command(self, link: PeerLink, command: int, p: tuple[float, ...]) -> int:
        needed = _REQUIRED_PARAMS.get(command, 0)
        if not all(math.isfinite(v) for v in p[:needed]):
            # NaN means "unchanged/default" in most params (MAVSDK sends NaN for unused
            # ones); these leading params are ids, flags or modes and must be numbers.
            return RESULT_DENIED
        p = tuple(0.0 if math.isnan(v) and i < 6 else v for i, v in enumerate(p))
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in STREAMABLE:
                return RESULT_UNSUPPORTED
            if msg_id == HEARTBEAT and self.ap.flavor is Flavor.PX4:
                return RESULT_FAILED  # PX4 SITL: HEARTBEAT at 10 Hz refused (measured)
            if interval_us < 0:
                link.set_rate(msg_id, None, self.ap.t_s)
            else:
                hz = DEFAULT_RATES_HZ[Flavor.PX4].get(msg_id, 1.0) if interval_us == 0 \
                    else min(MAX_RATE_HZ, 1e6 / interval_us)  # PX4's onboard defaults
                link.set_rate(msg_id, 1.0 / hz, self.ap.t_s, self.ap.telemetry_shared_phase)
                self._next_due_min = self.ap.t_s
            return RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or (
                command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(p[0]) == AUTOPILOT_VERSION):
            self._after_ack.append(self._autopilot_version())
            return RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id not in STREAMABLE:
                return RESULT_UNSUPPORTED
            reply = self._telemetry_message(msg_id)
            if reply is None:  # e.g. no target to echo now
                return RESULT_TEMPORARILY_REJECTED
            self._after_ack.append(reply)
            return RESULT_ACCEPTED
        return self.ap.command(command, p).result

    # -- parameters --------------------------------------------------------------------------

    def _encode_param(self, value: float, is_int: bool) -> tuple[float, int]:
        if not is_int:
            return value, mavlink.MAV_PARAM_TYPE_REAL32
        if self.ap.flavor is Flavor.PX4:  # PX4: int32 bits in the float (bytewise)
            return struct.unpack("<f", struct.pack("<i", int(value)))[0], \
                mavlink.MAV_PARAM_TYPE_INT32
        return float(int(value)), mavlink.MAV_PARAM_TYPE_INT32  # ArduPilot: C cast

    def _decode_param(self, value: float, is_int: bool) -> float:
        if is_int and self.ap.flavor is Flavor.PX4:
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return value

    def _send_param(self, link: PeerLink, index: int) -> None:
        names = list(self.ap.params)
        name = names[index]
        spec = self.ap.param_spec(name)
        value, ptype = self._encode_param(self.ap.params[name], spec.is_int)
        self._send(link, mavlink.MAVLink_param_value_message(
            name.encode(), value, ptype, len(names), index))

    # -- send ---------------------------------------------------------------------------------

    def _send(self, link: PeerLink, msg) -> None:
        link.peer.send(msg)

    def _send_to(self, msg, link: Any) -> None:
        """``send(msg, peer)`` as the mission protocol calls it (its peer is our link)."""
        self._send(link, msg)

    def _tick_after(self, t_s: float) -> float:
        """The first scheduler tick after ``t_s`` (less a nanosecond against rounding)."""
        tick = self.ap.telemetry_tick_s
        return (math.floor(t_s / tick + 1e-6) + 1) * tick - 1e-9

    def _send_telemetry(self) -> None:
        """Send every stream that is due, on the autopilot's scheduler tick
        (``Autopilot.telemetry_tick_s``), in its send order."""
        if self._px4_rule:
            self._send_px4_streams()
            return
        now = self.ap.t_s
        next_min = math.inf
        cache: dict[int, object] = {}
        quiet = getattr(self.ap, "telemetry_suppressed", False)  # a dropout fault
        rank = self._send_rank
        for link in self.links.values():
            due_ids = [k for k, due in link.next_due_s.items() if now >= due]
            if rank:
                due_ids.sort(key=lambda k: (rank.get(k, len(rank)), k))
            for msg_id in due_ids:
                if msg_id in cache:
                    msg = cache[msg_id]
                else:
                    msg = cache[msg_id] = None if quiet else self._telemetry_message(msg_id)
                if msg is not None:
                    self._send(link, msg)
                # Deadline schedule: the next one is due one interval after this one.
                link.next_due_s[msg_id] = max(link.next_due_s[msg_id] + link.interval_s[msg_id],
                                              now - PLANT_DT_S)
            if link.next_due_s:
                next_min = min(next_min, *link.next_due_s.values())
        self._next_due_min = next_min

    def _send_px4_streams(self) -> None:
        """PX4's rule (module docstring), per link, on this tick."""
        now = self.ap.t_s
        tick = round(now / self.ap.telemetry_tick_s)
        next_min = math.inf
        cache: dict[int, object] = {}
        quiet = self.ap.telemetry_suppressed
        rank = self._send_rank
        topics = self._topics
        for link in self.links.values():
            for msg_id in sorted(link.interval_s, key=lambda k: (rank.get(k, len(rank)), k)):
                interval = link.interval_s[msg_id]
                last = link.last_sent_s.get(msg_id)
                if last is not None:
                    if now - last <= interval - PX4_MARGIN_S:
                        next_min = min(next_min, last + interval - PX4_MARGIN_S)
                        continue
                topic = topics.get(msg_id)
                if topic is not None and tick % topic[0] != topic[1]:
                    next_min = min(next_min, now)  # due: wait for the topic's next sample
                    continue
                if msg_id in cache:
                    msg = cache[msg_id]
                else:
                    msg = cache[msg_id] = self._telemetry_message(msg_id)
                if msg is None:  # send() false: nothing to send yet, try again next tick
                    next_min = min(next_min, now)
                    continue
                if not quiet:
                    self._send(link, msg)
                if last is None:
                    last = now
                else:
                    last = last + interval if now - last < 1.5 * interval else now
                link.last_sent_s[msg_id] = last
                next_min = min(next_min, last + interval - PX4_MARGIN_S)
        self._next_due_min = next_min

    def _announce_origin(self) -> None:
        """GPS_GLOBAL_ORIGIN and HOME_POSITION once, unasked, when the estimator sets its
        origin (ArduPilot does so; measured on ArduCopter SITL)."""
        if self._origin_sent or not self.ap.announces_origin or not self.ap.origin_valid:
            return
        self._origin_sent = True
        for msg in (self._gps_global_origin(), self._home_position()):
            for link in self.links.values():
                self._send(link, msg)

    def _drain_status_texts(self) -> None:
        texts = self.ap.status_texts
        while texts:
            severity, text = texts.popleft()
            msg = mavlink.MAVLink_statustext_message(severity, text[:50].encode())
            for link in self.links.values():
                self._send(link, msg)

    def _telemetry_message(self, msg_id: int):
        """The message ``msg_id`` as the autopilot would send it now, or None when there
        is nothing to send (no target to echo, no estimate yet)."""
        encode = self._encoders.get(msg_id)
        if encode is None:
            raise ValueError(f"message {msg_id} is not streamable")
        if not self.ap.telemetry_available(_NAMES[msg_id]):
            return None
        return encode()

    # -- encoders, one per streamable message (``_encoders``) -----------------------------

    def _stamp_us(self, t_s: float) -> int:
        """Simulated time ``t_s`` on the autopilot's clock (``clock_skew``) [us]."""
        return int(round(t_s * self._clock_rate * 1e6))

    @property
    def _t_ms(self) -> int:
        return (self._stamp_us(self.ap.t_s) // 1000) & 0xFFFFFFFF

    @property
    def _t_us(self) -> int:
        return self._stamp_us(self.ap.t_s)

    def _heartbeat(self):
        ap = self.ap
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self._autopilot_type, ap.base_mode, ap.custom_mode,
            ap.system_status, 3)  # mavlink_version 3: a fixed value, no generated constant

    def _attitude_quaternion(self):
        m = self.ap.reported
        q, w = m.attitude_q, self.ap.reported_rates_rad_s
        return mavlink.MAVLink_attitude_quaternion_message(
            self._t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0])

    def _local_position_ned(self):
        m = self.ap.reported
        return mavlink.MAVLink_local_position_ned_message(self._t_ms, *m.position_m,
                                                          *m.velocity_m_s)

    def _highres_imu(self):
        m = self.ap.reported
        return mavlink.MAVLink_highres_imu_message(
            self._t_us, *m.accel_body_m_s2, *m.gyro_rad_s, 0.0, 0.0, 0.0, 1013.25, 0.0,
            -m.position_m[2], 25.0, _IMU_UPDATED, 0)

    def _odometry(self):
        m = self.ap.reported
        p, q, w = m.position_m, m.attitude_q, self.ap.reported_rates_rad_s
        nan21 = [math.nan] * 21
        if self.ap.flavor is Flavor.PX4:
            # streams/ODOMETRY.hpp on EKF2's vehicle_odometry: pose and velocity in
            # LOCAL_NED (measured: child_frame_id 1), variances on the diagonals (EKF2's;
            # the plant's stand-ins), estimator AUTOPILOT, quality 0 (EKF2 leaves it)
            pose, vel = list(nan21), list(nan21)
            for i in (0, 6, 11):
                pose[i], vel[i] = 0.04, 0.009
            for i in (15, 18, 20):
                pose[i] = 0.0004
            return mavlink.MAVLink_odometry_message(
                self._t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *p,
                list(q), *m.velocity_m_s, *w, pose, vel, 0,
                mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0)
        # pose in LOCAL_NED, velocity and rates in BODY_FRD (child frame)
        vb = q_rotate_inv(q, m.velocity_m_s)
        return mavlink.MAVLink_odometry_message(
            self._t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *p, list(q),
            *vb, *w, nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)

    def _timesync_request(self):
        # PX4 streams TIMESYNC requests on its links (mavlink_timesync.cpp via
        # lib/timesync: tc1 0, ts1 its own time in ns; measured 10 Hz on the onboard link)
        return mavlink.MAVLink_timesync_message(0, self._t_us * 1000)

    def _sys_status(self):
        bits = self.ap.sys_status_sensors
        if bits is None:
            healthy = _SENSORS
            if self.ap.position_valid:
                healthy |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
            bits = (_SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK,
                    _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK, healthy)
        return mavlink.MAVLink_sys_status_message(*bits, 100, 16000, -1, 100, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          self.ap.landed_state)

    def _attitude(self):
        m = self.ap.reported
        qw, qx, qy, qz = m.attitude_q
        roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx))))
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return mavlink.MAVLink_attitude_message(self._t_ms, roll, pitch, yaw,
                                               *self.ap.reported_rates_rad_s)

    def _geodetic(self) -> tuple[int, int, int, float, float]:
        """(lat degE7, lon degE7, alt AMSL mm, ground speed m/s, course deg) now."""
        n, e, d = self.ap.reported.position_m
        vn, ve, _ = self.ap.reported.velocity_m_s
        lat = int(round((ORIGIN_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)) * 1e7))
        lon = int(round((ORIGIN_LON_DEG + math.degrees(
            e / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))))) * 1e7))
        alt_mm = int(round((HOME_ALT_AMSL_M - d) * 1000.0))
        return lat, lon, alt_mm, math.hypot(vn, ve), math.degrees(math.atan2(ve, vn)) % 360.0

    def _global_position_int(self):
        lat, lon, alt_mm, _, _ = self._geodetic()
        _, _, d = self.ap.reported.position_m
        vn, ve, vd = self.ap.reported.velocity_m_s
        return mavlink.MAVLink_global_position_int_message(
            self._t_ms, lat, lon, alt_mm, int(round(-d * 1000.0)), int(vn * 100),
            int(ve * 100), int(vd * 100), 65535)

    def _gps_raw_int(self):
        lat, lon, alt_mm, ground, cog = self._geodetic()
        fix = self.ap.gps_fix_type
        return mavlink.MAVLink_gps_raw_int_message(
            self._t_us, fix, lat, lon, alt_mm, 80, 120, int(ground * 100),
            int(cog * 100) % 36000, 12 if fix else 0)

    def _vfr_hud(self):
        ap = self.ap
        _, _, _, ground, cog = self._geodetic()
        _, _, d = ap.reported.position_m
        throttle = int(round(100.0 * ap._thrust_u)) if ap.armed else 0
        return mavlink.MAVLink_vfr_hud_message(ground, ground, int(cog), throttle,
                                              HOME_ALT_AMSL_M - d,
                                              -ap.reported.velocity_m_s[2])

    def _home_position(self):
        if not self.ap.origin_valid:
            return None
        return mavlink.MAVLink_home_position_message(
            int(round(ORIGIN_LAT_DEG * 1e7)), int(round(ORIGIN_LON_DEG * 1e7)),
            int(HOME_ALT_AMSL_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, self._t_us)

    def _gps_global_origin(self):
        if not self.ap.origin_valid:
            return None
        return mavlink.MAVLink_gps_global_origin_message(
            int(round(ORIGIN_LAT_DEG * 1e7)), int(round(ORIGIN_LON_DEG * 1e7)),
            int(HOME_ALT_AMSL_M * 1000), self._t_us)

    def _ekf_status_report(self):
        if self.ap.estimator_message != "EKF_STATUS_REPORT":  # PX4 sends ESTIMATOR_STATUS
            return None
        return mavlink.MAVLink_ekf_status_report_message(self.ap.estimator_flags, 0.1, 0.1,
                                                         0.1, 0.1, 0.0)

    def _estimator_status(self):
        if self.ap.estimator_message != "ESTIMATOR_STATUS":  # ArduPilot: EKF_STATUS_REPORT
            return None
        return mavlink.MAVLink_estimator_status_message(
            self._t_us, self.ap.estimator_flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.02, 0.02)

    def _battery_status(self):
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
            [4000, 4000, 4000, 4000] + [65535] * 6, -1, -1, -1, 100)

    def _system_time(self):
        unix_us = int((self._unix_at_zero_s + self.ap.t_s) * 1e6)  # the host's wall clock
        return mavlink.MAVLink_system_time_message(unix_us, self._t_ms)

    def _attitude_target(self):
        # read-only echo of what the autopilot's attitude/rate loops follow; an
        # autopilot without it (or with no target now) sends nothing
        target = getattr(self.ap, "attitude_target", None)
        if target is None:
            return None
        return mavlink.MAVLink_attitude_target_message(
            (self._stamp_us(target.time_s) // 1000) & 0xFFFFFFFF, target.type_mask,
            [float(v) for v in target.q], *(float(v) for v in target.body_rates_rad_s),
            float(target.thrust))

    def _position_target_local_ned(self):
        target = getattr(self.ap, "position_target", None)
        if target is None:
            return None
        return mavlink.MAVLink_position_target_local_ned_message(
            (self._stamp_us(target.time_s) // 1000) & 0xFFFFFFFF, mavlink.MAV_FRAME_LOCAL_NED,
            target.type_mask, *target.position_m, *target.velocity_m_s,
            *target.acceleration_m_s2, target.yaw_rad, target.yaw_rate_rad_s)

    def _autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        caps |= (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                 if self.ap.flavor is Flavor.PX4
                 else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        return mavlink.MAVLink_autopilot_version_message(
            caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.config.system_id)
