"""Wind for the plant: mean wind, a seeded Gauss-Markov gust and scripted 1-cos gusts.

The wind enters the paper's model through the drag (5), which is computed with the
air-relative velocity ``v - wind``; it is part of the lumped force d_f in (1).
All vectors are NED [m/s].
"""

from __future__ import annotations

import math

import numpy as np

from offboard.config.world import WindConfig
from offboard.types import Vec3

_BLOCK = 4096  # gust samples drawn per numpy call (3 normals each)


class WindField:
    """Seeded wind: ``velocity = mean + gust + sum(events)``.

    The gust follows ``dg = -g / T dt + sigma sqrt(2 / T) dW`` per axis, advanced with its
    exact discretisation ``g <- phi g + sigma sqrt(1 - phi^2) n``, ``phi = exp(-dt / T)``,
    ``n ~ N(0, 1)``; it starts from the stationary distribution, so its std is
    ``gust_std_m_s`` at every time. Same ``seed`` -> the same sequence.

    The owner of the simulation clock calls :meth:`step` once per plant step;
    ``QuadrotorPlant`` only reads :meth:`velocity_m_s`.
    """

    def __init__(self, config: WindConfig, seed: int) -> None:
        self.config = config
        self._rng = np.random.default_rng([seed, 0])
        self._normals: list[float] = []
        self._phi_dt_s = math.nan  # dt for which _phi and _kick were computed
        self._phi = 0.0
        self._kick = 0.0
        sigma = config.gust_std_m_s
        self._gust = (sigma * self._normal(), sigma * self._normal(), sigma * self._normal())

    def _normal(self) -> float:
        if not self._normals:
            self._normals = self._rng.standard_normal(3 * _BLOCK).tolist()
            self._normals.reverse()  # pop() from the end yields them in drawn order
        return self._normals.pop()

    def step(self, dt_s: float) -> None:
        """Advance the gust by ``dt_s`` [s]."""
        sigma = self.config.gust_std_m_s
        if sigma == 0.0:
            return
        if dt_s != self._phi_dt_s:
            self._phi_dt_s = dt_s
            self._phi = math.exp(-dt_s / self.config.gust_time_constant_s)
            self._kick = sigma * math.sqrt(1.0 - self._phi * self._phi)
        phi, kick = self._phi, self._kick
        gx, gy, gz = self._gust
        self._gust = (
            phi * gx + kick * self._normal(),
            phi * gy + kick * self._normal(),
            phi * gz + kick * self._normal(),
        )

    @property
    def gust_m_s(self) -> Vec3:
        """The current Gauss-Markov gust, without mean and events [m/s]."""
        return self._gust

    def velocity_m_s(self, t_s: float) -> Vec3:
        """Wind velocity (NED) at time ``t_s``: mean + current gust + events [m/s]."""
        mx, my, mz = self.config.mean_m_s
        gx, gy, gz = self._gust
        wx, wy, wz = mx + gx, my + gy, mz + gz
        for event in self.config.events:
            ex, ey, ez = event.velocity_m_s(t_s)
            wx, wy, wz = wx + ex, wy + ey, wz + ez
        return (wx, wy, wz)
