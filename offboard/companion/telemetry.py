"""Vehicle-state intake from MAVLink telemetry, with the autopilot's clock mapped to ours.

PX4 and ArduPilot stamp telemetry with their boot time (``time_boot_ms``, ``time_usec``).
The controller takes ``dt`` from these stamps (never from when a datagram happened to be
read), and the watchdog compares their mapped time with the companion's monotonic
clock to know how old the data is.

``ClockMap``: ``offset = local - remote`` is the link latency plus the clocks'
difference; its minimum over a sliding window is the least-delayed sample, so
``remote + min_offset`` is the local time at which the sample was taken (within the
minimum latency). A remote clock that jumps back (autopilot reboot) resets the window.

``TelemetryIntake.handle(msg, local_s)`` consumes LOCAL_POSITION_NED, ODOMETRY,
ATTITUDE_QUATERNION and HIGHRES_IMU and returns a new ``VehicleState`` whenever a new
position or attitude sample completes the picture; it tracks each stream's rate and age.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from offboard.control.rotation import q_normalize, q_rotate
from offboard.control.thrust_model import G_M_S2
from offboard.types import ZERO3, Quat, Vec3, VehicleState

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
POSE_MESSAGES = ("LOCAL_POSITION_NED", "ODOMETRY")
ATTITUDE_MESSAGES = ("ATTITUDE_QUATERNION", "ODOMETRY")
POSE_PROPAGATION_MAX_S = 0.02
"""How old a pose sample may be (s, behind the attitude sample of a tick) and still be
carried forward to the tick's time: a few telemetry periods at 200-250 Hz."""


class ClockMap:
    """Remote boot time (s) -> local monotonic time (s), by a windowed minimum offset."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self._mins: deque[tuple[float, float]] = deque()  # (local_s, offset), increasing
        self._last_remote: float | None = None

    @property
    def offset_s(self) -> float | None:
        return self._mins[0][1] if self._mins else None

    def update(self, remote_s: float, local_s: float) -> None:
        if self._last_remote is not None and remote_s < self._last_remote - 1.0:
            self._mins.clear()  # the autopilot rebooted
        self._last_remote = remote_s
        off = local_s - remote_s
        mins = self._mins
        while mins and mins[-1][1] >= off:
            mins.pop()
        mins.append((local_s, off))
        while mins[0][0] < local_s - self.window_s:
            mins.popleft()

    def to_local(self, remote_s: float) -> float:
        off = self.offset_s
        if off is None:
            raise ValueError("ClockMap.to_local before any sample")
        return remote_s + off


@dataclass
class StreamStats:
    """Per-message receive statistics (local monotonic time)."""

    count: int = 0
    last_local_s: float = -math.inf
    last_sample_s: float = -math.inf  # the sample's own (mapped) time
    rate_hz: float = 0.0

    def seen(self, local_s: float, sample_s: float) -> None:
        if self.count and local_s > self.last_local_s:
            inst = 1.0 / (local_s - self.last_local_s)
            self.rate_hz = inst if self.count == 1 else 0.9 * self.rate_hz + 0.1 * inst
        self.count += 1
        self.last_local_s = local_s
        self.last_sample_s = sample_s


class TelemetryIntake:
    """Latest position, velocity, attitude, rates and IMU; a VehicleState per new sample."""

    def __init__(self, clock: ClockMap | None = None) -> None:
        self.clock = clock or ClockMap()
        self.streams: dict[str, StreamStats] = {}
        self._p: Vec3 | None = None
        self._v: Vec3 | None = None
        self._q: Quat | None = None
        self._w: Vec3 = ZERO3
        self._f_body: Vec3 | None = None
        self._t_pose = -math.inf
        self._t_att = -math.inf
        self._t_imu = -math.inf
        self.rejected = 0

    def _stamp(self, name: str, remote_s: float, local_s: float) -> float:
        self.clock.update(remote_s, local_s)
        t = self.clock.to_local(remote_s)
        self.streams.setdefault(name, StreamStats()).seen(local_s, t)
        return t

    def handle(self, msg, local_s: float) -> VehicleState | None:
        """Consume one decoded message; return a new state on each new attitude sample
        (ATTITUDE_QUATERNION or ODOMETRY): the loop's tick. Pose samples are stored and
        used by the next tick (carried forward to its time, see :meth:`state`): the
        autopilots send a tick's position and attitude together, stamped alike
        (ArduCopter SITL: identical time_boot_ms), so ticking on both would run the loop
        twice per sample and the rate cap would drop updates (170 Hz measured for 300 Hz
        of telemetry)."""
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(map(math.isfinite, vals)):
                self.rejected += 1
                return None
            t = self._stamp(kind, msg.time_boot_ms * 1e-3, local_s)
            self._p, self._v = vals[:3], vals[3:]
            self._t_pose = t
            return None  # the attitude sample of the same tick runs the loop
        elif kind == "ATTITUDE_QUATERNION":
            vals = (msg.q1, msg.q2, msg.q3, msg.q4, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if not all(map(math.isfinite, vals)) or abs(sum(x * x for x in vals[:4]) - 1) > 0.1:
                self.rejected += 1
                return None
            t = self._stamp(kind, msg.time_boot_ms * 1e-3, local_s)
            self._q = q_normalize(vals[:4])
            self._w = vals[4:]
            self._t_att = t
        elif kind == "ODOMETRY":
            q = tuple(msg.q)
            vals = (msg.x, msg.y, msg.z, *q, msg.vx, msg.vy, msg.vz, msg.rollspeed,
                    msg.pitchspeed, msg.yawspeed)
            if (not all(map(math.isfinite, vals)) or msg.frame_id != MAV_FRAME_LOCAL_NED
                    or abs(sum(x * x for x in q) - 1) > 0.1):
                self.rejected += 1
                return None
            t = self._stamp(kind, msg.time_usec * 1e-6, local_s)
            self._q = q_normalize(q)
            v = (msg.vx, msg.vy, msg.vz)
            self._v = q_rotate(self._q, v) if msg.child_frame_id == MAV_FRAME_BODY_FRD else v
            self._p = (msg.x, msg.y, msg.z)
            self._w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            self._t_pose = self._t_att = t
        elif kind == "HIGHRES_IMU":
            vals = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
            if not all(map(math.isfinite, vals)):
                self.rejected += 1
                return None
            self._t_imu = self._stamp(kind, msg.time_usec * 1e-6, local_s)
            self._f_body = vals[:3]
            return None
        else:
            return None
        return self.state()

    def state(self) -> VehicleState | None:
        """The current picture, stamped with its newest pose/attitude sample time ``t``.

        A pose sample older than ``t`` by at most ``POSE_PROPAGATION_MAX_S`` is carried
        forward to ``t`` with its velocity and the IMU's acceleration (``p + v dt + a
        dt^2 / 2``, ``v + a dt``): ArduPilot sends a tick's ATTITUDE_QUATERNION before its
        LOCAL_POSITION_NED (a stream bucket goes out in message-id order), so the loop,
        which ticks on the attitude, would otherwise pair it with the previous tick's
        position, 2.5-5 ms old: at 7 m/s a 2-3 cm lag along the track (ArduCopter SITL,
        measured). Older poses are used as they are (the watchdog judges their age)."""
        if self._p is None or self._v is None or self._q is None:
            return None
        if self._f_body is None:
            a = ZERO3
        else:
            r = q_rotate(self._q, self._f_body)
            a = (r[0], r[1], r[2] + G_M_S2)
        t = max(self._t_pose, self._t_att)
        p, v = self._p, self._v
        dt = t - self._t_pose
        if 0.0 < dt <= POSE_PROPAGATION_MAX_S:
            h = 0.5 * dt * dt
            p = (p[0] + v[0] * dt + a[0] * h, p[1] + v[1] * dt + a[1] * h,
                 p[2] + v[2] * dt + a[2] * h)
            v = (v[0] + a[0] * dt, v[1] + a[1] * dt, v[2] + a[2] * dt)
        return VehicleState(t, p, v, a, self._q, self._w)

    def age_s(self, now_s: float) -> float:
        """Age of the older of the pose and attitude samples (s, local clock)."""
        return now_s - min(self._t_pose, self._t_att)

    def imu_age_s(self, now_s: float) -> float:
        """Age of the newest IMU sample (s, local clock; inf before any): the acceleration
        of every state comes from it (the tracking law's ``e_a``)."""
        return now_s - self._t_imu

    def position_age_s(self, now_s: float) -> float:
        """Age of the newest pose sample (s, local clock; inf before any)."""
        return now_s - self._t_pose

    def rate_hz(self, name: str) -> float:
        s = self.streams.get(name)
        return s.rate_hz if s else 0.0
