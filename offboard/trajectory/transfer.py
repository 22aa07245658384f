"""Rest-to-rest straight-line transfers, and chains of trajectories.

``Transfer(start, end, max_speed, max_accel)``: ``p = a + (b - a) s(t / T)`` with the
order-7 smoothstep ``s`` (C3 at both ends, so jerk and snap are continuous and start and
end at zero: a take-off or a return that a flatness-based controller can follow). ``T``
is the shortest time respecting both limits: peak speed ``s'(1/2) D / T = 2.1875 D / T``
and peak acceleration ``max|s''| D / T^2 = 7.513 D / T^2``.

``Brake(position, velocity, max_accel)``: from a moving state to rest, ``v = v0 (1 - s(u))``
with the same smoothstep (acceleration starts and ends at zero), ``T = 2.1875 |v0| /
max_accel``, stopping ``v0 T / 2`` ahead; then the point is held. What an operator's stop
flies: hold where the vehicle is, as fast as the vehicle may brake.

``Chain(parts)`` plays trajectories one after the other (each should start where the
previous ended, at rest).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from offboard.trajectory.base import Trajectory
from offboard.types import Reference, Vec3

_PEAK_S1 = 2.1875  # max s'(u) = 140 (1/4)^3 at u = 1/2
_PEAK_S2 = 7.5132  # max |s''(u)| (at u = 0.2764 and 0.7236)


def _smoothstep7_derivs(u: float) -> tuple[float, float, float, float, float]:
    """s and its first four derivatives in u."""
    g = u * (1.0 - u)
    gp = 1.0 - 2.0 * u
    u4 = u * u * u * u
    s = u4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    return (s, 140.0 * g ** 3, 420.0 * g * g * gp, 840.0 * g * (1.0 - 5.0 * g),
            840.0 * gp * (1.0 - 10.0 * g))


def _along(t_s: float, a: Vec3, d: Vec3, k: tuple[float, float, float, float, float],
           yaw_rad: float) -> Reference:
    """The reference ``a + d k0`` moving along ``d``: velocity ``d k1`` .. snap ``d k4``."""
    k0, k1, k2, k3, k4 = k
    return Reference(
        t_s,
        (a[0] + d[0] * k0, a[1] + d[1] * k0, a[2] + d[2] * k0),
        (d[0] * k1, d[1] * k1, d[2] * k1),
        (d[0] * k2, d[1] * k2, d[2] * k2),
        (d[0] * k3, d[1] * k3, d[2] * k3),
        (d[0] * k4, d[1] * k4, d[2] * k4),
        yaw_rad=yaw_rad,
    )


class Transfer(Trajectory):
    def __init__(self, start_m: Vec3, end_m: Vec3, max_speed_m_s: float, max_accel_m_s2: float,
                 yaw_rad: float = 0.0, min_duration_s: float = 1.0) -> None:
        if max_speed_m_s <= 0.0:
            raise ValueError(f"max_speed_m_s = {max_speed_m_s} must be > 0")
        if max_accel_m_s2 <= 0.0:
            raise ValueError(f"max_accel_m_s2 = {max_accel_m_s2} must be > 0")
        self.start_m = tuple(start_m)
        self.delta_m = tuple(e - s for s, e in zip(start_m, end_m, strict=True))
        dist = math.sqrt(sum(d * d for d in self.delta_m))
        self.duration_s = max(min_duration_s, _PEAK_S1 * dist / max_speed_m_s,
                              math.sqrt(_PEAK_S2 * dist / max_accel_m_s2))
        self.yaw_rad = yaw_rad

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        T = self.duration_s
        s, s1, s2, s3, s4 = _smoothstep7_derivs(tau_s / T)
        return _along(t_s, self.start_m, self.delta_m,
                      (s, s1 / T, s2 / T ** 2, s3 / T ** 3, s4 / T ** 4), self.yaw_rad)


def _smoothstep7_integral(u: float) -> float:
    """The integral of s from 0 to u (1/2 at u = 1)."""
    u5 = u ** 5
    return u5 * (7.0 + u * (-14.0 + u * (10.0 - 2.5 * u)))


class Brake(Trajectory):
    def __init__(self, position_m: Vec3, velocity_m_s: Vec3, max_accel_m_s2: float,
                 yaw_rad: float = 0.0, min_duration_s: float = 0.5) -> None:
        if max_accel_m_s2 <= 0.0:
            raise ValueError(f"max_accel_m_s2 = {max_accel_m_s2} must be > 0")
        self.start_m = tuple(position_m)
        self.v0 = tuple(velocity_m_s)
        speed = math.sqrt(sum(v * v for v in self.v0))
        self.duration_s = max(min_duration_s, _PEAK_S1 * speed / max_accel_m_s2)
        self.yaw_rad = yaw_rad

    @property
    def stop_m(self) -> Vec3:
        """Where the vehicle comes to rest."""
        return self.sample(self.duration_s).position_m

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        T = self.duration_s
        u = tau_s / T
        s, s1, s2, s3, _ = _smoothstep7_derivs(u)
        return _along(t_s, self.start_m, self.v0,
                      (T * (u - _smoothstep7_integral(u)), 1.0 - s, -s1 / T, -s2 / T ** 2,
                       -s3 / T ** 3), self.yaw_rad)


class Chain(Trajectory):
    def __init__(self, parts: Sequence[Trajectory]) -> None:
        if not parts:
            raise ValueError("parts must not be empty")
        self.parts = tuple(parts)
        self._starts = []
        t = 0.0
        for p in self.parts:
            self._starts.append(t)
            t += p.duration_s
        self.duration_s = t

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        for start, part in zip(reversed(self._starts), reversed(self.parts), strict=True):
            if tau_s >= start:
                r = part.sample(tau_s - start)
                return Reference(t_s, r.position_m, r.velocity_m_s, r.acceleration_m_s2,
                                 r.jerk_m_s3, r.snap_m_s4, r.yaw_rad, r.yaw_rate_rad_s,
                                 r.yaw_accel_rad_s2)
        raise AssertionError("unreachable")
