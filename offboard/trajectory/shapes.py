"""Closed-form shapes: figure-eight, helix, and a polyline with blended corners.

Figure-eight and helix follow a curve ``p(theta)`` whose phase rate is ramped like the
circle's arc speed (``offboard.trajectory.circle``): at rest for ``settle_s``, an order-7
smoothstep from 0 to the cruise rate over ``ramp_s``, ``cruise_s`` at the cruise rate,
the mirrored ramp down, ``settle_s`` at rest. With ``w_k`` the k-th time derivative of
theta and ``P_k = d^k p / d theta^k``, Faa di Bruno's formula gives::

    velocity = P1 w1
    accel    = P2 w1^2 + P1 w2
    jerk     = P3 w1^3 + 3 P2 w1 w2 + P1 w3
    snap     = P4 w1^4 + 6 P3 w1^2 w2 + P2 (3 w2^2 + 4 w1 w3) + P1 w4

and the ramps (w2, w3, w4 zero at their ends) make the reference C4 where they meet
rest and cruise, like the circle's.

``Figure8`` is Gerono's lemniscate ``n = a sin theta, e = b sin 2 theta`` around the
centre (the crossing point, where it starts), rotated by ``axis_deg``; its speed
``w1 sqrt(a^2 cos^2 theta + 4 b^2 cos^2 2 theta)`` is largest at the crossing, so the
cruise phase rate is ``speed_m_s / sqrt(a^2 + 4 b^2)``: ``speed_m_s`` is the exact peak
speed.

``Helix`` is a circle (azimuth convention of ``Circle``) climbing ``climb_m_s`` per
second at cruise: ``p = c + R e_r(theta) - (climb / w_cruise) (theta - theta_0) e3``,
so the climb rate ramps with the horizontal speed and ``speed_m_s`` is the 3-D speed at
cruise.

``Polyline`` flies straight legs between vertices at ``speed_m_s`` and rounds each
corner by blending the velocity from ``V u_in`` to ``V u_out`` with the order-7
smoothstep over ``tau = 2.1875 |dv| / corner_accel_m_s2`` (the blend's peak
acceleration is then ``corner_accel_m_s2``), centred on the time the unblended path
would pass the vertex. The smoothstep is point-symmetric, so the path is back on the
next leg exactly when the blend ends; the corner is cut by ``0.0684 |dv| tau`` and the
speed dips to ``V cos(turn / 2)`` at mid-corner, never to zero (turns of more than
170 deg are refused). The start and the stop are the same blend from and to rest. This
is neither a min-snap fit (which would bow the legs) nor a chain of rest-to-rest
transfers (which stops at every corner); the reference is C4, with snap continuous.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

from offboard.trajectory.base import Trajectory, finite, non_negative, positive, vec3
from offboard.trajectory.smoothstep import RampProfile, smoothstep7
from offboard.types import ZERO3, Reference, Vec3

_PEAK_S1 = 2.1875  # max s'(u) of the order-7 smoothstep, at u = 1/2
_HALF_TURN_S = 0.068359375  # S(1/2) = int_0^1/2 s(u) du
_MAX_TURN_DEG = 170.0  # sharper corners would all but stop the vehicle


def _chain(p1: float, p2: float, p3: float, p4: float, w1: float, w2: float, w3: float,
           w4: float) -> tuple[float, float, float, float]:
    """Velocity .. snap of one coordinate from its theta-derivatives (Faa di Bruno)."""
    w1_sq = w1 * w1
    return (
        p1 * w1,
        p2 * w1_sq + p1 * w2,
        p3 * w1_sq * w1 + 3.0 * p2 * w1 * w2 + p1 * w3,
        p4 * w1_sq * w1_sq + 6.0 * p3 * w1_sq * w2 + p2 * (3.0 * w2 * w2 + 4.0 * w1 * w3)
        + p1 * w4,
    )


class Figure8(Trajectory):
    """Gerono lemniscate around ``center_m``, starting and ending on the crossing path.

    Args:
        center_m: NED crossing point [m]; its down component is the altitude.
        half_length_m: ``a``, reach of each lobe from the centre along the axis [m], > 0.
        half_width_m: ``b``, half-width of each lobe across the axis [m], > 0.
        speed_m_s: peak speed at cruise [m/s] (reached at the crossing), > 0.
        ramp_s: each phase-rate ramp [s], > 0.
        cruise_s: time at the cruise phase rate [s], >= 0 (one loop takes
            ``2 pi sqrt(a^2 + 4 b^2) / speed_m_s``).
        axis_deg: direction of the long axis from north towards east [deg].
        yaw_rad: fixed heading [rad] (use ``with_yaw`` for other modes).
        settle_s: rest at each end [s], >= 0.
    """

    def __init__(
        self,
        center_m: Sequence[float],
        half_length_m: float,
        half_width_m: float,
        speed_m_s: float,
        ramp_s: float,
        cruise_s: float,
        axis_deg: float = 0.0,
        yaw_rad: float = 0.0,
        settle_s: float = 1.0,
    ) -> None:
        self.center_m = vec3(center_m, "center_m")
        self.half_length_m = positive(half_length_m, "half_length_m", "m")
        self.half_width_m = positive(half_width_m, "half_width_m", "m")
        self.speed_m_s = positive(speed_m_s, "speed_m_s", "m/s")
        ramp_s = positive(ramp_s, "ramp_s", "s")
        cruise_s = non_negative(cruise_s, "cruise_s", "s")
        self.axis_deg = finite(axis_deg, "axis_deg", "deg")
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")
        settle_s = non_negative(settle_s, "settle_s", "s")
        a, b = self.half_length_m, self.half_width_m
        self.rate_rad_s = self.speed_m_s / math.sqrt(a * a + 4.0 * b * b)
        """Cruise phase rate [rad/s]."""
        self._phase = RampProfile(self.rate_rad_s, ramp_s, cruise_s, settle_s)
        self.duration_s = self._phase.duration_s
        self.loops = self._phase.theta_total / (2.0 * math.pi)
        """Number of loops flown (each loop passes the crossing twice)."""
        self._cos = math.cos(math.radians(self.axis_deg))
        self._sin = math.sin(math.radians(self.axis_deg))

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, *self._parts(tau_s), self.yaw_rad, 0.0, 0.0)

    def _parts(self, tau_s: float) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3]:
        """Position .. snap at ``tau_s``."""
        theta, w1, w2, w3, w4 = self._phase(tau_s)
        a, b = self.half_length_m, self.half_width_m
        s1, c1 = math.sin(theta), math.cos(theta)
        s2, c2 = 2.0 * s1 * c1, c1 * c1 - s1 * s1
        x = a * s1  # along the axis
        y = b * s2  # across it
        xv, xa, xj, xs = _chain(a * c1, -a * s1, -a * c1, a * s1, w1, w2, w3, w4)
        yv, ya, yj, ys = _chain(
            2.0 * b * c2, -4.0 * b * s2, -8.0 * b * c2, 16.0 * b * s2, w1, w2, w3, w4
        )
        co, si = self._cos, self._sin
        cn, ce, cd = self.center_m
        return (
            (cn + co * x - si * y, ce + si * x + co * y, cd),
            (co * xv - si * yv, si * xv + co * yv, 0.0),
            (co * xa - si * ya, si * xa + co * ya, 0.0),
            (co * xj - si * yj, si * xj + co * yj, 0.0),
            (co * xs - si * ys, si * xs + co * ys, 0.0),
        )

    def __repr__(self) -> str:
        return (
            f"Figure8(center_m={self.center_m}, half_length_m={self.half_length_m:g}, "
            f"half_width_m={self.half_width_m:g}, speed_m_s={self.speed_m_s:g})"
        )


class Helix(Trajectory):
    """A climbing circle around the vertical through ``center_m``.

    Args:
        center_m: NED centre [m] at the start altitude (its down component).
        radius_m: radius [m], > 0.
        speed_m_s: 3-D speed at cruise [m/s], > |climb_m_s|.
        climb_m_s: climb rate at cruise [m/s], positive up (down decreases).
        ramp_s, cruise_s, settle_s: timeline as ``Circle`` [s].
        start_angle_rad: azimuth of the start point from the centre [rad], from north
            towards east.
        clockwise: direction seen from above.
        yaw_rad: fixed heading [rad].
    """

    def __init__(
        self,
        center_m: Sequence[float],
        radius_m: float,
        speed_m_s: float,
        climb_m_s: float,
        ramp_s: float,
        cruise_s: float,
        start_angle_rad: float = 0.0,
        clockwise: bool = False,
        yaw_rad: float = 0.0,
        settle_s: float = 1.0,
    ) -> None:
        self.center_m = vec3(center_m, "center_m")
        self.radius_m = positive(radius_m, "radius_m", "m")
        self.speed_m_s = positive(speed_m_s, "speed_m_s", "m/s")
        self.climb_m_s = finite(climb_m_s, "climb_m_s", "m/s")
        if abs(self.climb_m_s) >= self.speed_m_s:
            raise ValueError(
                f"climb_m_s = {self.climb_m_s:g} m/s must be smaller in magnitude than "
                f"speed_m_s = {self.speed_m_s:g} m/s"
            )
        ramp_s = positive(ramp_s, "ramp_s", "s")
        cruise_s = non_negative(cruise_s, "cruise_s", "s")
        self.start_angle_rad = finite(start_angle_rad, "start_angle_rad", "rad")
        self.clockwise = bool(clockwise)
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")
        settle_s = non_negative(settle_s, "settle_s", "s")
        horizontal = math.sqrt(self.speed_m_s**2 - self.climb_m_s**2)
        self.rate_rad_s = horizontal / self.radius_m
        """Cruise phase rate [rad/s] (angular rate about the vertical)."""
        self._phase = RampProfile(self.rate_rad_s, ramp_s, cruise_s, settle_s)
        self.duration_s = self._phase.duration_s
        self._sigma = 1.0 if self.clockwise else -1.0
        self._down_per_rad = -self.climb_m_s / self.rate_rad_s
        self.climb_m = self.climb_m_s / self.rate_rad_s * self._phase.theta_total
        """Total height gained [m] (negative for a descent)."""

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, *self._parts(tau_s), self.yaw_rad, 0.0, 0.0)

    def _parts(self, tau_s: float) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3]:
        """Position .. snap at ``tau_s``."""
        phi, w1, w2, w3, w4 = self._phase(tau_s)
        R, k = self.radius_m, self._sigma
        theta = self.start_angle_rad + k * phi
        c, s = math.cos(theta), math.sin(theta)
        # d/dphi of (cos theta, sin theta) = k (-sin, cos); k^2 = 1.
        nv, na, nj, ns = _chain(-k * R * s, -R * c, k * R * s, R * c, w1, w2, w3, w4)
        ev, ea, ej, es = _chain(k * R * c, -R * s, -k * R * c, R * s, w1, w2, w3, w4)
        h = self._down_per_rad
        cn, ce, cd = self.center_m
        return (
            (cn + R * c, ce + R * s, cd + h * phi),
            (nv, ev, h * w1),
            (na, ea, h * w2),
            (nj, ej, h * w3),
            (ns, es, h * w4),
        )

    def __repr__(self) -> str:
        return (
            f"Helix(center_m={self.center_m}, radius_m={self.radius_m:g}, "
            f"speed_m_s={self.speed_m_s:g}, climb_m_s={self.climb_m_s:g})"
        )


class Polyline(Trajectory):
    """Straight legs between ``waypoints_m`` at ``speed_m_s``, corners blended.

    Args:
        waypoints_m: NED vertices [m], at least 2, consecutive ones distinct; the path
            starts at the first and stops at the last, and cuts the inner corners.
        speed_m_s: speed on the legs [m/s], > 0.
        ramp_s: start and stop ramps [s], > 0.
        corner_accel_m_s2: peak acceleration in each corner blend [m/s^2], > 0.
        yaw_rad: fixed heading [rad].
        settle_s: rest at each end [s], >= 0.

    Raises ValueError when a leg is too short for the blends at its two ends (lower the
    speed or raise ``corner_accel_m_s2``) or a corner turns by more than 170 deg.
    """

    def __init__(
        self,
        waypoints_m: Sequence[Sequence[float]],
        speed_m_s: float,
        ramp_s: float,
        corner_accel_m_s2: float,
        yaw_rad: float = 0.0,
        settle_s: float = 1.0,
    ) -> None:
        points = [vec3(p, f"waypoints_m[{i}]") for i, p in enumerate(waypoints_m)]
        if len(points) < 2:
            raise ValueError(f"waypoints_m has {len(points)} point(s); need at least 2")
        self.waypoints_m = tuple(points)
        self.speed_m_s = V = positive(speed_m_s, "speed_m_s", "m/s")
        self.ramp_s = positive(ramp_s, "ramp_s", "s")
        self.corner_accel_m_s2 = positive(corner_accel_m_s2, "corner_accel_m_s2", "m/s^2")
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")
        self.settle_s = non_negative(settle_s, "settle_s", "s")

        legs, units = [], []
        for i in range(len(points) - 1):
            d = tuple(b - a for a, b in zip(points[i], points[i + 1], strict=True))
            length = math.sqrt(sum(x * x for x in d))
            if length < 1e-6:
                raise ValueError(
                    f"waypoints_m[{i + 1}] = {list(points[i + 1])} duplicates waypoints_m[{i}]"
                )
            legs.append(length)
            units.append(tuple(x / length for x in d))
        # One blend per vertex: velocity V u_(k-1) -> V u_k (u_-1 = u_N = 0).
        velocities = [(0.0, 0.0, 0.0)] + [tuple(V * x for x in u) for u in units]
        velocities.append((0.0, 0.0, 0.0))
        widths = []
        for k in range(len(points)):
            dv = [b - a for a, b in zip(velocities[k], velocities[k + 1], strict=True)]
            if k in (0, len(points) - 1):
                widths.append(self.ramp_s)
                continue
            cos_turn = sum(a * b for a, b in zip(units[k - 1], units[k], strict=True))
            turn_deg = math.degrees(math.acos(max(-1.0, min(1.0, cos_turn))))
            if turn_deg > _MAX_TURN_DEG:
                raise ValueError(
                    f"waypoints_m[{k}] turns by {turn_deg:.1f} deg; at most "
                    f"{_MAX_TURN_DEG:g} deg (a reversal would stop the vehicle)"
                )
            dv_norm = math.sqrt(sum(x * x for x in dv))
            widths.append(_PEAK_S1 * dv_norm / self.corner_accel_m_s2)
        for i, length in enumerate(legs):
            needed = 0.5 * V * (widths[i] + widths[i + 1])
            if length < needed - 1e-9:
                raise ValueError(
                    f"waypoints_m[{i}] .. [{i + 1}]: leg of {length:.2f} m is shorter than "
                    f"the {needed:.2f} m its blends need at speed_m_s = {V:g} m/s (lower "
                    f"speed_m_s, shorten ramp_s or raise corner_accel_m_s2)"
                )
        # Blend k is centred on the time the unblended path passes vertex k.
        t_vertex = self.settle_s + 0.5 * self.ramp_s
        blends = []  # (start time, position at start, velocity before, dv, width)
        position = points[0]
        for k, width in enumerate(widths):
            start = t_vertex - 0.5 * width
            before = velocities[k]
            dv = tuple(b - a for a, b in zip(velocities[k], velocities[k + 1], strict=True))
            # Position at the blend's start: vertex k minus half a width of travel.
            position = tuple(p - 0.5 * width * v for p, v in zip(points[k], before, strict=True))
            blends.append((start, position, before, dv, width))
            if k < len(legs):
                t_vertex += legs[k] / V
        self._blends = blends
        self._starts = [b[0] for b in blends]
        self.duration_s = blends[-1][0] + blends[-1][4] + self.settle_s
        self.corner_widths_s = tuple(widths[1:-1])
        """Duration of each corner blend [s]."""

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, *self._parts(tau_s), self.yaw_rad, 0.0, 0.0)

    def _parts(self, tau_s: float) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3]:
        """Position .. snap at ``tau_s``."""
        k = bisect.bisect_right(self._starts, tau_s) - 1
        if k < 0:
            return self.waypoints_m[0], ZERO3, ZERO3, ZERO3, ZERO3
        start, (pn, pe, pd), (vn, ve, vd), (dn, de, dd), width = self._blends[k]
        dt = tau_s - start
        if dt >= width:  # on the straight leg after blend k
            half = 0.5 * width
            ln, le, ld = vn + dn, ve + de, vd + dd
            run = dt - width
            return (
                (pn + vn * width + dn * half + ln * run, pe + ve * width + de * half + le * run,
                 pd + vd * width + dd * half + ld * run),
                (ln, le, ld),
                ZERO3,
                ZERO3,
                ZERO3,
            )
        S, s, s1, s2, s3 = smoothstep7(dt / width)
        S *= width
        s1 /= width
        s2 /= width * width
        s3 /= width * width * width
        return (
            (pn + vn * dt + dn * S, pe + ve * dt + de * S, pd + vd * dt + dd * S),
            (vn + dn * s, ve + de * s, vd + dd * s),
            (dn * s1, de * s1, dd * s1),
            (dn * s2, de * s2, dd * s2),
            (dn * s3, de * s3, dd * s3),
        )

    def corner_cut_m(self, vertex: int) -> float:
        """Distance [m] by which the path passes inside interior vertex ``vertex``."""
        _, _, _, dv, width = self._blends[vertex]
        return _HALF_TURN_S * width * math.sqrt(sum(x * x for x in dv))

    def __repr__(self) -> str:
        return (
            f"Polyline(vertices={len(self.waypoints_m)}, speed_m_s={self.speed_m_s:g}, "
            f"corner_accel_m_s2={self.corner_accel_m_s2:g})"
        )


