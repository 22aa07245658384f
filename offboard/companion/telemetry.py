"""Vehicle-state intake from MAVLink telemetry, with the autopilot's clock mapped to ours.

PX4 and ArduPilot stamp telemetry with their boot time (``time_boot_ms``, ``time_usec``).
The controller takes ``dt`` from these stamps (never from when a datagram happened to be
read), and samples the reference at a sample's own time mapped onto the companion's
monotonic clock. How old the data is (the watchdog, the readiness wait) is measured by
arrival: the local time the newest sample of each stream was received.

``ClockMap``: ``offset = local - remote`` is the link latency plus the clocks'
difference, and the clocks do not run at one rate: PX4 SITL's runs about 1.5 % slower
than the host's (measured: the offset grew 90 ms in 6 s), a plant that falls behind
real time does the same, and a flight controller's crystal differs from the
companion's by tens of ppm for hours. The map follows the lower envelope of the
offsets (the least-delayed samples) as a line in remote time: the minimum of each
``bucket_s`` is a point of it, the slope is fitted through the last ``window_s`` of
points by least squares, the line is lowered onto the lowest of them, and a sample
below the line moves it down at once, so no sample is ever mapped to after its own
arrival. A remote clock that jumps back (autopilot reboot) starts it afresh.

``TelemetryIntake.handle(msg, local_s)`` consumes LOCAL_POSITION_NED, ATTITUDE_QUATERNION
and HIGHRES_IMU and returns a new ``VehicleState`` on each new attitude sample; it tracks
each stream's rate and arrival. ODOMETRY, which PX4 also sends (30 Hz by default on its
onboard link), is not used: it is EKF2's output again, position, velocity and attitude
of the same ticks (PX4 SITL: its stamps equal LOCAL_POSITION_NED's, measured; in PX4's
code it carries ``timestamp_sample`` where those carry the publication ``timestamp``,
``streams/ODOMETRY.hpp``), so it adds nothing to the two streams the companion asks
for at its loop rate, and taking it as a tick of its own would run the loop on a
duplicate at another rate.
"""

from __future__ import annotations

import math
from collections import deque

from offboard.control.rotation import q_normalize, q_rotate
from offboard.control.thrust_model import G_M_S2
from offboard.types import ZERO3, Quat, Vec3, VehicleState

POSE_PROPAGATION_MAX_S = 0.02
"""How old a pose sample may be (s, behind the attitude sample of a tick) and still be
carried forward to the tick's time: a few telemetry periods at 200-250 Hz."""
REBOOT_JUMP_S = 1.0
"""A remote stamp this far (s) behind the previous one means the autopilot restarted."""


class ClockMap:
    """Remote boot time (s) -> local monotonic time (s): ``local = remote + offset(remote)``
    with ``offset`` a line on the lower envelope of the observed offsets (module doc).

    bucket_s: the span (s, local) of which each minimum offset becomes a point;
    window_s: how far back (s) the points for the slope reach.
    """

    def __init__(self, bucket_s: float = 0.5, window_s: float = 10.0) -> None:
        self.bucket_s = bucket_s
        self._points: deque[tuple[float, float]] = deque(maxlen=max(2, round(window_s
                                                                          / bucket_s)))
        self._reset()

    def _reset(self) -> None:
        self._points.clear()
        self._bucket_end = -math.inf  # local time at which the current bucket closes
        self._low: tuple[float, float] | None = None  # (remote, offset): bucket minimum
        self._r0 = 0.0  # the line: offset = _a + _b (remote - _r0)
        self._a: float | None = None
        self._b = 0.0
        self._last_remote: float | None = None

    @property
    def offset_s(self) -> float | None:
        """The offset at the newest remote stamp (s), None before any sample."""
        return None if self._a is None else self._line(self._last_remote)

    @property
    def skew(self) -> float:
        """d offset / d remote: how much faster (+) the local clock runs than the remote."""
        return self._b

    def _line(self, remote_s: float) -> float:
        return self._a + self._b * (remote_s - self._r0)

    def update(self, remote_s: float, local_s: float) -> None:
        if self._last_remote is not None and remote_s < self._last_remote - REBOOT_JUMP_S:
            self._reset()
        self._last_remote = remote_s
        off = local_s - remote_s
        if local_s >= self._bucket_end:
            if self._low is not None:
                self._points.append(self._low)
                self._fit()
            self._low = None
            self._bucket_end = local_s + self.bucket_s
        if self._low is None or off < self._low[1]:
            self._low = (remote_s, off)
        if self._a is None:
            self._r0, self._a = remote_s, off
        elif off < self._line(remote_s):
            self._a -= self._line(remote_s) - off  # never map a sample after its arrival

    def _fit(self) -> None:
        pts = self._points
        n = len(pts)
        r0 = pts[-1][0]
        if n >= 2:
            mr = sum(r for r, _ in pts) / n - r0
            mo = sum(o for _, o in pts) / n
            srr = sum((r - r0 - mr) ** 2 for r, _ in pts)
            b = (sum((r - r0 - mr) * (o - mo) for r, o in pts) / srr) if srr > 0.0 else 0.0
        else:
            b = 0.0
        a = min(o - b * (r - r0) for r, o in pts)  # the line under every point
        self._r0, self._a, self._b = r0, a, b

    def to_local(self, remote_s: float) -> float:
        if self._a is None:
            raise ValueError("ClockMap.to_local before any sample")
        return remote_s + self._line(remote_s)

    def to_remote(self, local_s: float) -> float:
        """The inverse of :meth:`to_local`: the autopilot's clock at local time ``local_s``."""
        if self._a is None:
            raise ValueError("ClockMap.to_remote before any sample")
        return (local_s - self._a + self._b * self._r0) / (1.0 + self._b)


RATE_WINDOW_S = 1.0
"""The span of the autopilot's stamps over which a stream's rate is counted [s]."""


class StreamStats:
    """A stream's rate per second of the autopilot's own clock (its stamps), counted over
    the last ``RATE_WINDOW_S`` of them. A lockstep SITL slowed by a busy host (PX4 SITL at
    0.8 x real time under steal time: 125 Hz of positions arrived at 99 Hz) sends as many
    samples per second of its physics as ever; a link that loses samples shows in the
    stamps as much as in the arrivals."""

    def __init__(self) -> None:
        self._stamps: deque[float] = deque()  # the autopilot's stamps (s), the last 1 s

    @property
    def rate_hz(self) -> float:
        st = self._stamps
        span = st[-1] - st[0] if len(st) > 1 else 0.0
        return (len(st) - 1) / span if span > 0.0 else 0.0

    def seen(self, remote_s: float) -> None:
        """One sample, stamped ``remote_s`` by the autopilot."""
        st = self._stamps
        if st and remote_s < st[-1]:
            st.clear()  # the autopilot's clock went back (a reboot): count afresh
        st.append(remote_s)
        while remote_s - st[0] > RATE_WINDOW_S:
            st.popleft()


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
        self._t_att = -math.inf  # its sample time (local clock, mapped from the stamp)
        self._rx_pose = -math.inf  # arrival times (local clock) of the same samples
        self._rx_att = -math.inf
        self._rx_imu = -math.inf
        self._s_pose = -math.inf  # the autopilot's own stamps of the pose and attitude (s)
        self._s_att = -math.inf
        self.rejected = 0

    def _stamp(self, name: str, remote_s: float, local_s: float) -> float:
        self.clock.update(remote_s, local_s)
        t = self.clock.to_local(remote_s)
        self.streams.setdefault(name, StreamStats()).seen(remote_s)
        return t

    def handle(self, msg, local_s: float) -> VehicleState | None:
        """Consume one decoded message; return a new state on each new attitude sample
        (ATTITUDE_QUATERNION): the loop's tick. Pose samples are stored and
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
            stamp = msg.time_boot_ms * 1e-3
            t = self._stamp(kind, stamp, local_s)
            self._p, self._v = vals[:3], vals[3:]
            self._rx_pose, self._s_pose = local_s, stamp
            return None  # the attitude sample of the same tick runs the loop
        elif kind == "ATTITUDE_QUATERNION":
            vals = (msg.q1, msg.q2, msg.q3, msg.q4, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if not all(map(math.isfinite, vals)) or abs(sum(x * x for x in vals[:4]) - 1) > 0.1:
                self.rejected += 1
                return None
            stamp = msg.time_boot_ms * 1e-3
            t = self._stamp(kind, stamp, local_s)
            self._q = q_normalize(vals[:4])
            self._w = vals[4:]
            self._t_att, self._rx_att, self._s_att = t, local_s, stamp
        elif kind == "HIGHRES_IMU":
            vals = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
            if not all(map(math.isfinite, vals)):
                self.rejected += 1
                return None
            self._stamp(kind, msg.time_usec * 1e-6, local_s)
            self._rx_imu = local_s
            self._f_body = vals[:3]
            return None
        else:
            return None
        return self.state()

    def state(self) -> VehicleState | None:
        """The current picture, stamped with its attitude sample's time ``t`` (the loop
        ticks on attitude samples; a pose stamped later, as MAVSDK's by their receive
        time, must not move the tick's time).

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
        t, stamp = self._t_att, self._s_att  # the tick: the attitude sample
        p, v = self._p, self._v
        dt = stamp - self._s_pose  # on the autopilot's clock: the vehicle's time
        if 0.0 < dt <= POSE_PROPAGATION_MAX_S:
            h = 0.5 * dt * dt
            p = (p[0] + v[0] * dt + a[0] * h, p[1] + v[1] * dt + a[1] * h,
                 p[2] + v[2] * dt + a[2] * h)
            v = (v[0] + a[0] * dt, v[1] + a[1] * dt, v[2] + a[2] * dt)
        return VehicleState(t, p, v, a, self._q, self._w, stamp)

    def age_s(self, now_s: float) -> float:
        """Time since the older of the newest pose and attitude samples arrived (s, local
        clock; inf before any)."""
        return now_s - min(self._rx_pose, self._rx_att)

    def imu_age_s(self, now_s: float) -> float:
        """Time since the newest IMU sample arrived (s, local clock; inf before any): the
        acceleration of every state comes from it (the tracking law's ``e_a``)."""
        return now_s - self._rx_imu

    def vehicle_now_s(self, now_s: float) -> float:
        """The autopilot's clock at local time ``now_s`` (s): the time base of
        ``VehicleState.vehicle_time_s``; ``now_s`` itself before any sample."""
        try:
            return self.clock.to_remote(now_s)
        except ValueError:
            return now_s

    def position_age_s(self, now_s: float) -> float:
        """Time since the newest pose sample arrived (s, local clock; inf before any)."""
        return now_s - self._rx_pose

    def rate_hz(self, name: str) -> float:
        s = self.streams.get(name)
        return s.rate_hz if s else 0.0
