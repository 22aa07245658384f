"""Collective thrust in newtons <-> the autopilot's normalized 0..1 thrust.

Both autopilots model relative thrust as a blend of linear and quadratic in the
normalized command ``u``:

    rel(u) = f u^2 + (1 - f) u

with ``f`` = PX4 ``THR_MDL_FAC`` or ArduPilot ``MOT_THST_EXPO``. The hover command
``u_h`` (PX4 ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``) pins the scale:
``rel(u_h)`` gives ``m g``, so ``T(u) = m g rel(u) / rel(u_h)``. What this model gets
wrong (battery sag, a wrong hover estimate) is a force along the thrust axis that the
translational observer (24) estimates as part of ``d_f``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class ThrustModel:
    """Attributes:
    mass_kg: vehicle mass (kg).
    hover_thrust: normalized thrust that hovers, in (0, 1).
    curve_factor: ``f`` in [0, 1]: 0 linear, 1 quadratic in ``u``.
    """

    mass_kg: float
    hover_thrust: float
    curve_factor: float

    def __post_init__(self) -> None:
        if not 0.0 < self.hover_thrust < 1.0:
            raise ValueError(f"hover_thrust = {self.hover_thrust} is out of range (0 .. 1)")
        if not 0.0 <= self.curve_factor <= 1.0:
            raise ValueError(f"curve_factor = {self.curve_factor} is out of range (0 .. 1)")
        if self.mass_kg <= 0.0:
            raise ValueError(f"mass_kg = {self.mass_kg} must be positive")

    def _rel(self, u: float) -> float:
        f = self.curve_factor
        return f * u * u + (1.0 - f) * u

    @property
    def max_thrust_n(self) -> float:
        """Thrust at ``u = 1`` (N)."""
        return self.mass_kg * G_M_S2 / self._rel(self.hover_thrust)

    def to_newtons(self, u: float) -> float:
        """Collective thrust (N) for a normalized command ``u`` (clamped to 0..1)."""
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        return self.max_thrust_n * self._rel(u)

    def to_normalized(self, thrust_n: float) -> float:
        """Normalized command in 0..1 for a collective thrust (N), clamped."""
        r = thrust_n / self.max_thrust_n
        if r <= 0.0:
            return 0.0
        if r >= 1.0:
            return 1.0
        f = self.curve_factor
        # Positive root of f u^2 + (1 - f) u - r = 0, in the form that does not cancel
        # for small f (and is exact for f = 0).
        return 2.0 * r / ((1.0 - f) + math.sqrt((1.0 - f) ** 2 + 4.0 * f * r))
