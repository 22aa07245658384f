"""Wind for the plant: mean wind, a seeded Gauss-Markov gust and scripted 1-cos gusts.

The wind enters the paper's model through the drag (5), which is computed with the
air-relative velocity ``v - wind``; it is part of the lumped force d_f in (1).
All vectors are NED [m/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard.types import ZERO3, Vec3

_BLOCK = 4096  # gust samples drawn per numpy call (3 normals each)


@dataclass(frozen=True, slots=True)
class GustEvent:
    """A discrete "1-cos" gust: ``peak (1 - cos(2 pi (t - start) / duration)) / 2``.

    Zero outside ``start_s .. start_s + duration_s``; reaches ``peak_m_s`` (NED) halfway.
    """

    start_s: float
    duration_s: float
    peak_m_s: Vec3

    def __post_init__(self) -> None:
        if not self.duration_s > 0.0:
            raise ValueError(f"GustEvent.duration_s = {self.duration_s} must be > 0 s")

    def velocity_m_s(self, t_s: float) -> Vec3:
        """The gust's wind velocity at time ``t_s`` [m/s]."""
        phase = (t_s - self.start_s) / self.duration_s
        if not 0.0 < phase < 1.0:
            return ZERO3
        shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
        px, py, pz = self.peak_m_s
        return (shape * px, shape * py, shape * pz)


@dataclass(frozen=True, slots=True)
class WindConfig:
    """Wind description: mean (NED), turbulent gust std per axis, scripted gust events.

    ``gust_std_m_s`` is the stationary standard deviation of each axis of the gust and
    ``gust_time_constant_s`` its correlation time (first-order Gauss-Markov process).
    """

    mean_m_s: Vec3 = ZERO3
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    events: tuple[GustEvent, ...] = ()

    def __post_init__(self) -> None:
        if not self.gust_std_m_s >= 0.0:
            raise ValueError(f"WindConfig.gust_std_m_s = {self.gust_std_m_s} must be >= 0 m/s")
        if not self.gust_time_constant_s > 0.0:
            raise ValueError(
                f"WindConfig.gust_time_constant_s = {self.gust_time_constant_s} must be > 0 s"
            )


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
