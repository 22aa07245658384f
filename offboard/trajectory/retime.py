"""A trajectory whose clock can be slowed to a stop and started again: pause and continue.

``Retimed(base, max_accel_m_s2)`` plays ``base`` on its own time ``tau`` that runs at a
rate ``r(t)`` of wall time, 1 by default. :meth:`Retimed.pause` ramps ``r`` to 0 and
:meth:`Retimed.resume` back to 1, each ramp the order-7 smoothstep of
``offboard.trajectory.transfer`` (``r`` and its first three derivatives continuous, so the
reference's position, velocity, acceleration and jerk are continuous: no jump at either
end). The reference stays on the base's path, which keeps the vehicle inside the corridor
that was checked for feasibility and geofence; paused, it holds the point where ``tau``
stopped. By the chain rule, with ``p(tau)`` the base and primes its derivatives in ``tau``:

    v = r p'            a = r^2 p'' + r' p'
    j = r^3 p''' + 3 r r' p'' + r'' p'
    s = r^4 p'''' + 6 r^2 r' p''' + (3 r'^2 + 4 r r'') p'' + r''' p'

A ramp lasts ``T = 2.1875 |v|max / max_accel`` (the smoothstep's peak slope is 2.1875), so
the along-path deceleration ``r' |p'|`` stays under ``max_accel`` for the base's highest
speed ``|v|max``; from 15 m/s at 6 m/s^2 it takes 5.5 s and about 41 m of path.
"""

from __future__ import annotations

import math

from offboard.trajectory.base import Trajectory
from offboard.trajectory.transfer import _PEAK_S1, _smoothstep7_derivs
from offboard.types import Reference

MIN_RAMP_S = 0.5


def _smoothstep7_integral(u: float) -> float:
    """The integral of the smoothstep from 0 to ``u`` (1/2 at u = 1)."""
    u5 = u ** 5
    return u5 * (7.0 + u * (-14.0 + u * (10.0 - 2.5 * u)))


class Retimed(Trajectory):
    """``base`` on a clock that :meth:`pause` and :meth:`resume` ramp (module docstring).

    Times given to the methods are wall-clock times since the reference started [s], as
    :meth:`sample` takes them. ``duration_s`` is infinite: the leg is over when
    :meth:`done` says so (``tau`` has reached the base's duration).
    """

    def __init__(self, base: Trajectory, max_accel_m_s2: float, samples: int = 200) -> None:
        if max_accel_m_s2 <= 0.0:
            raise ValueError(f"max_accel_m_s2 = {max_accel_m_s2} must be > 0")
        self.base = base
        self.duration_s = math.inf
        self.max_accel_m_s2 = max_accel_m_s2
        n = max(2, samples)
        self.peak_speed_m_s = max(
            math.hypot(*base.sample(base.duration_s * k / (n - 1)).velocity_m_s)
            for k in range(n))
        # the current ramp: from rate r0 to r1 over [t0, t0 + ramp_s], tau(t0) = tau0
        self._t0, self._tau0, self._r0, self._r1, self._ramp_s = 0.0, 0.0, 1.0, 1.0, 0.0

    @property
    def paused(self) -> bool:
        """True once :meth:`pause` was called (the ramp may still be running)."""
        return self._r1 == 0.0

    def pause(self, t_s: float) -> float:
        """Ramp the clock to a stop from ``t_s``; returns the time the stop takes [s]."""
        return self._ramp(t_s, 0.0)

    def resume(self, t_s: float) -> float:
        """Ramp the clock back to full speed from ``t_s``; returns the ramp's time [s]."""
        return self._ramp(t_s, 1.0)

    def start_at_rest(self, tau_s: float) -> None:
        """Begin (at wall time 0) stopped at the base's ``tau_s`` and ramp up to full speed
        from there, as a continue does: a track resumed from rest where it was left."""
        self._t0, self._tau0, self._r0, self._r1, self._ramp_s = 0.0, tau_s, 0.0, 0.0, 0.0
        self.resume(0.0)

    def done(self, t_s: float) -> bool:
        return self.tau(t_s) >= self.base.duration_s

    def tau(self, t_s: float) -> float:
        """The base's time at wall time ``t_s`` [s]."""
        return self._warp(t_s)[0]

    def _ramp(self, t_s: float, target: float) -> float:
        tau, r = self._warp(t_s)[:2]
        if r == target and self._r1 == target:
            return 0.0
        ramp_s = max(MIN_RAMP_S, abs(target - r) * _PEAK_S1 * self.peak_speed_m_s
                     / self.max_accel_m_s2)
        self._t0, self._tau0, self._r0, self._r1, self._ramp_s = t_s, tau, r, target, ramp_s
        return ramp_s

    def _warp(self, t_s: float) -> tuple[float, float, float, float, float]:
        """tau and the rate with its first three time derivatives at ``t_s``."""
        dt = max(0.0, t_s - self._t0)
        r0, dr, T = self._r0, self._r1 - self._r0, self._ramp_s
        if dt >= T:  # after the ramp (or none): constant rate r1
            tau = self._tau0 + (r0 + 0.5 * dr) * T + self._r1 * (dt - T)
            return tau, self._r1, 0.0, 0.0, 0.0
        u = dt / T
        k0, k1, k2, k3, _ = _smoothstep7_derivs(u)
        tau = self._tau0 + r0 * dt + dr * T * _smoothstep7_integral(u)
        return tau, r0 + dr * k0, dr * k1 / T, dr * k2 / T ** 2, dr * k3 / T ** 3

    def sample(self, t_s: float) -> Reference:
        return self._evaluate(t_s, t_s)

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        tau, r, r1, r2, r3 = self._warp(t_s)
        b = self.base.sample(tau)
        if r == 1.0 and r1 == 0.0:
            return Reference(t_s, b.position_m, b.velocity_m_s, b.acceleration_m_s2,
                             b.jerk_m_s3, b.snap_m_s4, b.yaw_rad, b.yaw_rate_rad_s,
                             b.yaw_accel_rad_s2)
        v, a, j, s = b.velocity_m_s, b.acceleration_m_s2, b.jerk_m_s3, b.snap_m_s4
        rr = r * r
        ca = 3.0 * r1 * r1 + 4.0 * r * r2
        return Reference(
            t_s, b.position_m,
            tuple(r * v[i] for i in range(3)),
            tuple(rr * a[i] + r1 * v[i] for i in range(3)),
            tuple(rr * r * j[i] + 3.0 * r * r1 * a[i] + r2 * v[i] for i in range(3)),
            tuple(rr * rr * s[i] + 6.0 * rr * r1 * j[i] + ca * a[i] + r3 * v[i]
                  for i in range(3)),
            b.yaw_rad, r * b.yaw_rate_rad_s, rr * b.yaw_accel_rad_s2 + r1 * b.yaw_rate_rad_s)
