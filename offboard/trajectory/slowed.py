"""A trajectory flown slower along the same path, and the least slow-down its thrust needs.

``Slowed(base, k)`` is ``base`` on a clock ``k`` times slower: the same positions and yaw,
at time ``k t``; speeds divided by ``k``, accelerations by ``k^2``, jerk by ``k^3``, snap by
``k^4`` (chain rule with ``tau = t / k``). Slowing shrinks every limit the feasibility
check looks at; the thrust a drag costs falls with the speed.

:class:`ThrustEnvelope` samples a trajectory's velocity and acceleration once (numpy arrays:
a few thousand samples, not a per-tick path) and gives the peak thrust-to-weight ratio
that ``Slowed(base, k)`` needs against a drag ``D(v) = -(k_lin + c |v|) v`` in a fraction
of a millisecond, the same formula as :func:`offboard.trajectory.check_feasibility`: so the
companion can re-check a track with the drag it measured in flight, in the hover before
the track, without holding up its control loop.
"""

from __future__ import annotations

import math

import numpy as np

from offboard.trajectory.base import Trajectory
from offboard.trajectory.feasibility import G_M_S2
from offboard.types import Reference


class Slowed(Trajectory):
    """``base`` played ``factor`` (>= 1) times slower (module docstring)."""

    def __init__(self, base: Trajectory, factor: float) -> None:
        factor = float(factor)
        if not (math.isfinite(factor) and factor >= 1.0):
            raise ValueError(f"factor = {factor:g} must be >= 1")
        self.base = base
        self.factor = factor
        self.duration_s = base.duration_s * factor

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        k = self.factor
        r = self.base.sample(tau_s / k)
        k2, k3 = k * k, k * k * k
        v, a, j, s = r.velocity_m_s, r.acceleration_m_s2, r.jerk_m_s3, r.snap_m_s4
        return Reference(
            t_s, r.position_m,
            (v[0] / k, v[1] / k, v[2] / k),
            (a[0] / k2, a[1] / k2, a[2] / k2),
            (j[0] / k3, j[1] / k3, j[2] / k3),
            (s[0] / (k2 * k2), s[1] / (k2 * k2), s[2] / (k2 * k2)),
            r.yaw_rad, r.yaw_rate_rad_s / k, r.yaw_accel_rad_s2 / k2)


class ThrustEnvelope:
    """A trajectory's velocity [m/s] and acceleration [m/s^2] every ``dt_s`` (NED)."""

    def __init__(self, trajectory: Trajectory, dt_s: float = 0.01) -> None:
        n = max(1, math.ceil(trajectory.duration_s / dt_s))
        t = np.minimum(np.arange(n + 1) * dt_s, trajectory.duration_s)
        refs = [trajectory.sample(float(x)) for x in t]
        self.t_s = t
        self.v = np.array([r.velocity_m_s for r in refs])
        self.a = np.array([r.acceleration_m_s2 for r in refs])
        self.speed = np.sqrt(np.einsum("ij,ij->i", self.v, self.v))

    def peak_ratio(self, factor: float = 1.0, quadratic_per_kg: float = 0.0,
                   linear_per_kg: float = 0.0) -> tuple[float, float]:
        """The peak thrust-to-weight ratio of ``Slowed(trajectory, factor)`` against the
        drag ``c / m`` [1/m] and ``k_lin / m`` [1/s], and the time of the peak in the
        slowed trajectory [s]: ``|a + (c/m |v| + k_lin/m) v - g e3| / g``."""
        k = factor
        kd = quadratic_per_kg * self.speed / k + linear_per_kg  # [1/s]
        f = self.a / (k * k) + (kd / k)[:, None] * self.v
        f[:, 2] -= G_M_S2
        ratio = np.sqrt(np.einsum("ij,ij->i", f, f)) / G_M_S2
        i = int(np.argmax(ratio))
        return float(ratio[i]), float(self.t_s[i] * k)

    def least_slow_down(self, available: float, quadratic_per_kg: float = 0.0,
                        linear_per_kg: float = 0.0, max_factor: float = 2.0,
                        resolution: float = 0.01) -> float | None:
        """The least factor in [1, ``max_factor``] (rounded up to ``resolution``) at which
        the peak ratio is within ``available``; None when even ``max_factor`` is not."""
        def fits(k: float) -> bool:
            return self.peak_ratio(k, quadratic_per_kg, linear_per_kg)[0] <= available

        if fits(1.0):
            return 1.0
        if not fits(max_factor):
            return None
        lo, hi = 1.0, max_factor
        while hi - lo > resolution / 2:
            mid = 0.5 * (lo + hi)
            if fits(mid):
                hi = mid
            else:
                lo = mid
        return min(max_factor, math.ceil(hi / resolution - 1e-9) * resolution)
