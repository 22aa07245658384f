"""MAVLink over UDP for the emulated autopilot, like PX4 SITL: asyncio, pymavlink's codec.

The server binds one UDP socket (default 127.0.0.1:14580, PX4 SITL's local port for the
offboard link), sends to the configured peers (default 127.0.0.1:14540 for the offboard
API and 127.0.0.1:14550 for a ground station) and answers any peer that talks to it.
Each peer is a link with its own parser and its own message intervals
(MAV_CMD_SET_MESSAGE_INTERVAL applies to the link it arrived on).

Time: :meth:`MavlinkServer.run` steps the :class:`~sitl_plant.autopilot.Autopilot` in
1 ms simulated steps against ``time.monotonic()`` deadlines (``speed`` simulated seconds
per wall second); every MAVLink timestamp, telemetry interval and time-out is simulated
time. The codec is pymavlink's generated ``MAVLink`` object (``parse_buffer``,
``pack``), never ``mavutil``.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import urlparse

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.control.rotation import q_rotate_inv
from sitl_plant.autopilot import (
    ESTIMATOR_INIT_S,
    HOME_ALT_AMSL_M,
    PLANT_DT_S,
    RESULT_ACCEPTED,
    RESULT_DENIED,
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
STREAMABLE = (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, ATTITUDE_QUATERNION,
              LOCAL_POSITION_NED, HIGHRES_IMU, ODOMETRY, ATTITUDE, GLOBAL_POSITION_INT,
              GPS_RAW_INT, HOME_POSITION, BATTERY_STATUS, VFR_HUD)

ORIGIN_LAT_DEG = 47.397742
ORIGIN_LON_DEG = 8.545594
"""The stated geodetic origin (home, NED origin): PX4 SITL's default location, at
``HOME_ALT_AMSL_M`` (0 m) AMSL. NED -> geodetic by a flat-earth tangent plane."""
EARTH_RADIUS_M = 6378137.0
MAX_RATE_HZ = 250.0  # fastest telemetry stream (the plant steps at 1 kHz)

# PX4 streams its "onboard" set by default (rates in Hz); ArduPilot SITL streams nothing
# but HEARTBEAT until a client asks (PROTOCOL_NOTES: "telemetry is not streamed until
# rates are requested").
DEFAULT_RATES_HZ: dict[Flavor, dict[int, float]] = {
    Flavor.PX4: {HEARTBEAT: 1.0, SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 5.0,
                 ATTITUDE_QUATERNION: 50.0, LOCAL_POSITION_NED: 30.0, HIGHRES_IMU: 50.0,
                 ODOMETRY: 30.0, ATTITUDE: 20.0, GLOBAL_POSITION_INT: 5.0,
                 GPS_RAW_INT: 5.0, HOME_POSITION: 0.5, BATTERY_STATUS: 0.5, VFR_HUD: 4.0},
    Flavor.ARDUPILOT: {HEARTBEAT: 1.0},
}

CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
# command -> how many leading params must be finite (the rest: NaN -> 0, param7 kept)
_REQUIRED_PARAMS = {176: 2, 400: 1, 511: 2, 512: 1}

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
)


@dataclass(frozen=True)
class LinkConfig:
    """Where the server listens and whom it talks to unasked; ids of this vehicle."""

    bind: Address = ("127.0.0.1", 14580)
    peers: tuple[Address, ...] = (("127.0.0.1", 14540), ("127.0.0.1", 14550))
    system_id: int = 1
    component_id: int = 1


def parse_endpoints(urls: list[str]) -> LinkConfig:
    """``udpin://HOST:PORT`` (or ``udp://``) binds; ``udpout://HOST:PORT`` adds a peer.

    Without a ``udpout`` the PX4 SITL peers 14540 and 14550 are kept.
    """
    bind = LinkConfig.bind
    peers: list[Address] = []
    for url in urls:
        u = urlparse(url)
        if u.scheme not in ("udp", "udpin", "udpout") or u.port is None:
            raise ValueError(f"--mavlink {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT")
        addr = (u.hostname or "127.0.0.1", u.port)
        if u.scheme == "udpout":
            peers.append(addr)
        else:
            bind = addr
    return LinkConfig(bind, tuple(peers) if peers else LinkConfig.peers)


@dataclass
class Link:
    """One peer: its parser state and its telemetry schedule (simulated time)."""

    address: Address
    parser: mavlink.MAVLink
    interval_s: dict[int, float]
    next_due_s: dict[int, float] = field(default_factory=dict)

    def set_rate(self, msg_id: int, interval_s: float | None, now_s: float) -> None:
        if interval_s is None:
            self.interval_s.pop(msg_id, None)
            self.next_due_s.pop(msg_id, None)
        else:
            self.interval_s[msg_id] = interval_s
            self.next_due_s[msg_id] = now_s


@dataclass
class LinkStats:
    received: int = 0
    sent: int = 0
    bad_data: int = 0  # bad CRC, garbage, unknown ids, truncated frames
    rejected: int = 0  # decoded but not usable (NaN fields, wrong target, unsupported)
    overruns: int = 0  # times the scheduler fell > 0.2 s (wall) behind and skipped ahead


class MavlinkServer(asyncio.DatagramProtocol):
    """The autopilot's UDP MAVLink endpoint (see the module docstring)."""

    def __init__(self, autopilot: Autopilot, config: LinkConfig | None = None,
                 speed: float = 1.0) -> None:
        if not 0.0 < speed <= 1000.0:
            raise ValueError(f"speed = {speed} is out of range (0 .. 1000)")
        self.ap = autopilot
        self.config = config or LinkConfig()
        self.speed = speed
        self.stats = LinkStats()
        self.links: dict[Address, Link] = {}
        self._mav = mavlink.MAVLink(None, self.config.system_id, self.config.component_id)
        self._mav.robust_parsing = True
        self._transport: asyncio.DatagramTransport | None = None
        self._autopilot_type = (mavlink.MAV_AUTOPILOT_PX4 if autopilot.flavor is Flavor.PX4
                                else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        self._next_due_min = 0.0
        self._after_ack: list = []

    # -- lifecycle -------------------------------------------------------------------------

    async def start(self) -> Address:
        """Bind the socket; returns the bound address (port 0 picks a free port)."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: self,
                                                           local_addr=self.config.bind)
        self._transport = transport
        for peer in self.config.peers:
            self._link(peer)
        return transport.get_extra_info("sockname")[:2]

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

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
                self.stats.overruns += 1
                t0 += (due - done - max_batch) * wall_step
                due = done + max_batch
            while done < due:
                self.ap.step()
                done += 1
                if self.ap.t_s >= self._next_due_min:
                    self._send_telemetry()
            self._drain_status_texts()
            if on_second is not None and self.ap.t_s >= next_report:
                next_report += 1.0
                on_second(self)
            # Wake every ~2 ms of wall time, scheduled against the deadline, not a sum.
            deadline = t0 + (done + max(1, int(0.002 / wall_step))) * wall_step
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))

    # -- receive ---------------------------------------------------------------------------

    def datagram_received(self, data: bytes, addr: Address) -> None:
        link = self._link(addr[:2])
        try:
            msgs = link.parser.parse_buffer(data) or []
        except Exception:  # the codec raises on some malformed frames despite robust mode
            self.stats.bad_data += 1
            msgs = []
        if link.parser.buf_len():
            # A datagram carries whole frames: a leftover is a truncated frame. Drop it so
            # that it cannot swallow the start of the next datagram.
            self.stats.bad_data += 1
            link.parser.buf = bytearray()
            link.parser.buf_index = 0
            link.parser.expected_length = mavlink.HEADER_LEN_V1 + 2
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            self.stats.received += 1
            try:
                self._handle(link, msg)
            except (ValueError, OverflowError, struct.error):
                self.stats.rejected += 1

    def _link(self, addr: Address) -> Link:
        link = self.links.get(addr)
        if link is None:
            parser = mavlink.MAVLink(None, self.config.system_id, self.config.component_id)
            parser.robust_parsing = True
            now = self.ap.t_s
            link = Link(addr, parser, {k: 1.0 / v for k, v in
                                       DEFAULT_RATES_HZ[self.ap.flavor].items()})
            link.next_due_s = {k: now for k in link.interval_s}
            self.links[addr] = link
            self._next_due_min = now
        return link

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.config.system_id)

    def _handle(self, link: Link, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return
        if not self._for_us(msg):
            self.stats.rejected += 1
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
            self._send(link, mavlink.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
            for reply in self._after_ack:  # requested messages follow the ACK, as in PX4
                self._send(link, reply)
            self._after_ack.clear()
        elif kind == "SET_MODE":
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.ap.set_custom_mode(msg.custom_mode)
        elif kind == "SET_ATTITUDE_TARGET":
            rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
            if not self.ap.set_attitude_target(msg.type_mask, rates, msg.thrust):
                self.stats.rejected += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or not \
                    self.ap.set_position_target(
                        msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                        (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate):
                self.stats.rejected += 1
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
                self.stats.rejected += 1
        elif kind == "PARAM_SET":
            names = list(self.ap.params)
            spec = self.ap.param_spec(msg.param_id)
            if spec is None:
                self.stats.rejected += 1
                return
            value = self._decode_param(msg.param_value, spec.is_int)
            if not self.ap.set_param(msg.param_id, value):
                self.stats.rejected += 1
            self._send_param(link, names.index(msg.param_id))
        else:
            self.stats.rejected += 1  # understood by the codec, not by this autopilot

    def _command(self, link: Link, command: int, p: tuple[float, ...]) -> int:
        needed = _REQUIRED_PARAMS.get(command, 0)
        if not all(math.isfinite(v) for v in p[:needed]):
            # NaN means "unchanged/default" in most params (MAVSDK sends NaN for unused
            # ones); these leading params are ids, flags or modes and must be numbers.
            return RESULT_DENIED
        p = tuple(0.0 if math.isnan(v) and i < 6 else v for i, v in enumerate(p))
        if command == CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in STREAMABLE:
                return RESULT_UNSUPPORTED
            if interval_us < 0:
                link.set_rate(msg_id, None, self.ap.t_s)
            else:
                hz = DEFAULT_RATES_HZ[Flavor.PX4].get(msg_id, 1.0) if interval_us == 0 \
                    else min(MAX_RATE_HZ, 1e6 / interval_us)
                link.set_rate(msg_id, 1.0 / hz, self.ap.t_s)
                self._next_due_min = self.ap.t_s
            return RESULT_ACCEPTED
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES or (
                command == CMD_REQUEST_MESSAGE and int(p[0]) == AUTOPILOT_VERSION):
            self._after_ack.append(self._autopilot_version())
            return RESULT_ACCEPTED
        if command == CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id not in STREAMABLE:
                return RESULT_UNSUPPORTED
            self._after_ack.append(self._telemetry_message(msg_id))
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

    def _send_param(self, link: Link, index: int) -> None:
        names = list(self.ap.params)
        name = names[index]
        spec = self.ap.param_spec(name)
        value, ptype = self._encode_param(self.ap.params[name], spec.is_int)
        self._send(link, mavlink.MAVLink_param_value_message(
            name.encode(), value, ptype, len(names), index))

    # -- send ---------------------------------------------------------------------------------

    def _send(self, link: Link, msg) -> None:
        if self._transport is None:
            return
        self._transport.sendto(msg.pack(self._mav), link.address)
        self.stats.sent += 1

    def _send_telemetry(self) -> None:
        now = self.ap.t_s
        next_min = math.inf
        cache: dict[int, object] = {}
        for link in self.links.values():
            for msg_id, due in link.next_due_s.items():
                if now >= due:
                    msg = cache.get(msg_id)
                    if msg is None:
                        msg = cache[msg_id] = self._telemetry_message(msg_id)
                    self._send(link, msg)
                    # Deadline schedule: the next one is due one interval after this one.
                    due = max(due + link.interval_s[msg_id], now - PLANT_DT_S)
                    link.next_due_s[msg_id] = due
                next_min = min(next_min, due)
        self._next_due_min = next_min

    def _drain_status_texts(self) -> None:
        texts = self.ap.status_texts
        while texts:
            severity, text = texts.popleft()
            msg = mavlink.MAVLink_statustext_message(severity, text[:50].encode())
            for link in self.links.values():
                self._send(link, msg)

    def _telemetry_message(self, msg_id: int):
        ap = self.ap
        m = ap.measurement
        t_ms = int(ap.t_s * 1000.0) & 0xFFFFFFFF
        t_us = int(ap.t_s * 1e6)
        if msg_id == HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if ap.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
            return mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, self._autopilot_type, base, ap.custom_mode,
                status, 3)
        if msg_id == ATTITUDE_QUATERNION:
            q, w = m.attitude_q, m.gyro_rad_s
            return mavlink.MAVLink_attitude_quaternion_message(
                t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0])
        if msg_id == LOCAL_POSITION_NED:
            p, v = m.position_m, m.velocity_m_s
            return mavlink.MAVLink_local_position_ned_message(t_ms, *p, *v)
        if msg_id == HIGHRES_IMU:
            a, w = m.accel_body_m_s2, m.gyro_rad_s
            return mavlink.MAVLink_highres_imu_message(
                t_us, *a, *w, 0.0, 0.0, 0.0, 1013.25, 0.0, -m.position_m[2], 25.0,
                0b111111, 0)
        if msg_id == ODOMETRY:
            # PX4: pose in LOCAL_NED, velocity and rates in BODY_FRD (child frame).
            p, q, w = m.position_m, m.attitude_q, m.gyro_rad_s
            vb = q_rotate_inv(q, m.velocity_m_s)
            nan21 = [math.nan] * 21
            return mavlink.MAVLink_odometry_message(
                t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *p, list(q),
                *vb, *w, nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)
        if msg_id == SYS_STATUS:
            healthy = _SENSORS
            if ap.t_s >= ESTIMATOR_INIT_S:
                healthy |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
            return mavlink.MAVLink_sys_status_message(
                _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK,
                _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK, healthy,
                100, 16000, -1, 100, 0, 0, 0, 0, 0, 0)
        if msg_id == EXTENDED_SYS_STATE:
            return mavlink.MAVLink_extended_sys_state_message(0, ap.landed_state)
        if msg_id == ATTITUDE:
            qw, qx, qy, qz = m.attitude_q
            roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
            pitch = math.asin(max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx))))
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            return mavlink.MAVLink_attitude_message(t_ms, roll, pitch, yaw, *m.gyro_rad_s)
        if msg_id in (GLOBAL_POSITION_INT, GPS_RAW_INT, VFR_HUD):
            n, e, d = m.position_m
            vn, ve, vd = m.velocity_m_s
            lat = int(round((ORIGIN_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)) * 1e7))
            lon = int(round((ORIGIN_LON_DEG + math.degrees(
                e / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))))) * 1e7))
            alt_mm = int(round((HOME_ALT_AMSL_M - d) * 1000.0))
            ground = math.hypot(vn, ve)
            cog = math.degrees(math.atan2(ve, vn)) % 360.0
            if msg_id == GLOBAL_POSITION_INT:
                return mavlink.MAVLink_global_position_int_message(
                    t_ms, lat, lon, alt_mm, int(round(-d * 1000.0)), int(vn * 100),
                    int(ve * 100), int(vd * 100), 65535)
            if msg_id == GPS_RAW_INT:
                return mavlink.MAVLink_gps_raw_int_message(
                    t_us, 3, lat, lon, alt_mm, 80, 120, int(ground * 100),
                    int(cog * 100) % 36000, 12)
            throttle = int(round(100.0 * ap._thrust_u)) if ap.armed else 0
            return mavlink.MAVLink_vfr_hud_message(ground, ground, int(cog), throttle,
                                                  HOME_ALT_AMSL_M - d, -vd)
        if msg_id == HOME_POSITION:
            return mavlink.MAVLink_home_position_message(
                int(round(ORIGIN_LAT_DEG * 1e7)), int(round(ORIGIN_LON_DEG * 1e7)),
                int(HOME_ALT_AMSL_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                0.0, 0.0, 0.0, t_us)
        if msg_id == BATTERY_STATUS:
            return mavlink.MAVLink_battery_status_message(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                [4000, 4000, 4000, 4000] + [65535] * 6, -1, -1, -1, 100)
        raise ValueError(f"message {msg_id} is not streamable")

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
