"""A horizontal circle flown at a constant cruise speed, entered and left smoothly.

Timeline (t in s)::

    0 .. settle_s                 at rest at the start point
    .. + ramp_s                   speed 0 -> speed_m_s along an order-7 smoothstep
    .. + cruise_s                 constant speed_m_s
    .. + ramp_s                   speed speed_m_s -> 0 (the mirrored smoothstep)
    .. + settle_s = duration_s    at rest where the circle ended

The vehicle moves along the circle with arc speed v(t); the azimuth of its position
seen from the centre is ``theta = theta_0 + sigma * arc(t) / R`` (azimuth measured from
north towards east, like a compass bearing; ``sigma = +1`` for clockwise seen from above,
which in NED is the positive rotation about the down axis, ``-1`` for counterclockwise).

With ``e_r = (cos theta, sin theta, 0)``, ``e_t = (-sin theta, cos theta, 0)`` and
``w_k`` the k-th time derivative of theta (``w1 = sigma v / R``, ``w2 = sigma v' / R``,
``w3 = sigma v'' / R``, ``w4 = sigma v''' / R``), the chain rule gives closed forms::

    position = c + R e_r
    velocity = R w1 e_t
    accel    = R (w2 e_t - w1^2 e_r)
    jerk     = R ((w3 - w1^3) e_t - 3 w1 w2 e_r)
    snap     = R ((w4 - 6 w1^2 w2) e_t + (w1^4 - 4 w1 w3 - 3 w2^2) e_r)

At cruise (w2 = w3 = w4 = 0) the acceleration is the centripetal ``v^2 / R`` towards the
centre. The paper's test (14.2 m/s, 19.8 m/s^2) is a circle of about 10 m radius.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from offboard.trajectory.base import Trajectory, finite, non_negative, positive, vec3
from offboard.trajectory.smoothstep import RampProfile
from offboard.types import Reference

_ACCEL_SAMPLES_PER_RAMP = 2000  # dense search for the peak acceleration, once


class Circle(Trajectory):
    """Horizontal circle around ``center_m`` at the centre's altitude.

    Args:
        center_m: NED centre [m]; its down component is the flight altitude.
        radius_m: circle radius [m], > 0.
        speed_m_s: cruise arc speed [m/s], > 0.
        ramp_s: duration of each speed ramp [s], > 0.
        cruise_s: time at cruise speed [s], >= 0.
        start_angle_rad: azimuth of the start point seen from the centre [rad], from
            north towards east (0: start due north of the centre).
        clockwise: direction seen from above (True: north -> east -> south).
        yaw_rad: fixed heading [rad] (yaw rate zero throughout).
        settle_s: rest at each end [s], >= 0.
    """

    def __init__(
        self,
        center_m: Sequence[float],
        radius_m: float,
        speed_m_s: float,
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
        self.ramp_s = positive(ramp_s, "ramp_s", "s")
        self.cruise_s = non_negative(cruise_s, "cruise_s", "s")
        self.start_angle_rad = finite(start_angle_rad, "start_angle_rad", "rad")
        self.clockwise = bool(clockwise)
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")
        self.settle_s = non_negative(settle_s, "settle_s", "s")

        self._sigma = 1.0 if self.clockwise else -1.0
        # Arc length along the circle: rest, ramp to speed_m_s, cruise, ramp down, rest.
        self._arc = RampProfile(self.speed_m_s, self.ramp_s, self.cruise_s, self.settle_s)
        self.duration_s = self._arc.duration_s
        self.arc_length_m = self._arc.theta_total
        """Total distance flown along the circle [m]."""

        self.max_speed_m_s = self.speed_m_s
        """Peak speed [m/s]: reached at cruise (the smoothstep never overshoots)."""
        self.max_accel_m_s2 = self._peak_accel_m_s2()
        """Peak acceleration magnitude [m/s^2]: v^2/R at cruise unless the ramps are
        steeper; found by dense sampling of the ramp once, here."""

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        arc, v, v1, v2, v3 = self._arc(tau_s)
        R, k = self.radius_m, self._sigma / self.radius_m
        theta = self.start_angle_rad + k * arc
        c, s = math.cos(theta), math.sin(theta)
        w1, w2, w3, w4 = k * v, k * v1, k * v2, k * v3
        w1_sq = w1 * w1
        # (radial, tangential) components of each derivative, see the module docstring.
        vel_t = R * w1
        acc_r, acc_t = -R * w1_sq, R * w2
        jerk_r, jerk_t = -3.0 * R * w1 * w2, R * (w3 - w1_sq * w1)
        snap_r = R * (w1_sq * w1_sq - 4.0 * w1 * w3 - 3.0 * w2 * w2)
        snap_t = R * (w4 - 6.0 * w1_sq * w2)
        cx, cy, cz = self.center_m
        return Reference(
            t_s,
            (cx + R * c, cy + R * s, cz),
            (-vel_t * s, vel_t * c, 0.0),
            (acc_r * c - acc_t * s, acc_r * s + acc_t * c, 0.0),
            (jerk_r * c - jerk_t * s, jerk_r * s + jerk_t * c, 0.0),
            (snap_r * c - snap_t * s, snap_r * s + snap_t * c, 0.0),
            self.yaw_rad,
            0.0,
            0.0,
        )

    def _peak_accel_m_s2(self) -> float:
        # Only the ramps can beat the cruise value: |a|^2 = v'^2 + (v^2 / R)^2.
        peak_sq = (self.speed_m_s**2 / self.radius_m) ** 2
        for i in range(_ACCEL_SAMPLES_PER_RAMP + 1):
            tau = self._arc.t_up + self.ramp_s * i / _ACCEL_SAMPLES_PER_RAMP
            _, v, v1, _, _ = self._arc(tau)
            peak_sq = max(peak_sq, v1 * v1 + (v * v / self.radius_m) ** 2)
        return math.sqrt(peak_sq)

    def __repr__(self) -> str:
        return (
            f"Circle(center_m={self.center_m}, radius_m={self.radius_m:g}, "
            f"speed_m_s={self.speed_m_s:g}, ramp_s={self.ramp_s:g}, "
            f"cruise_s={self.cruise_s:g}, clockwise={self.clockwise})"
        )
