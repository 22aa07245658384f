"""Collective thrust in newtons <-> the autopilot's normalized 0..1 thrust: linear.

Both autopilots take the collective thrust of a setpoint as *linear* thrust, a fraction
of the maximum, and apply their own thrust curve per motor after the mixer: PX4 inverts
``THR_MDL_FAC`` in its output stage (``mixer_module`` motor functions), ArduPilot
``MOT_THST_EXPO`` in ``Thrust_Linearization::thrust_to_actuator``. Their hover thrust
(PX4 ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``) is in the same linear units. So

    T(u) = m g u / u_h,

with ``u_h`` the hover thrust; a companion that applied the curve itself would apply it
twice (``../shared/PROTOCOL_NOTES.md``). What the scale gets wrong (battery sag, a hover
estimate that has not converged) is a force along the thrust axis that the translational
observer (24) estimates as part of ``d_f``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

G_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class ThrustModel:
    """Attributes:
    mass_kg: vehicle mass (kg).
    hover_thrust: normalized (linear) thrust that hovers, in (0, 1).
    max_thrust_n: thrust at ``u = 1`` (N), ``m g / u_h``: derived, computed once (it is
        read three times per control tick).
    """

    mass_kg: float
    hover_thrust: float
    max_thrust_n: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.hover_thrust < 1.0:
            raise ValueError(f"hover_thrust = {self.hover_thrust} is out of range (0 .. 1)")
        if self.mass_kg <= 0.0:
            raise ValueError(f"mass_kg = {self.mass_kg} must be positive")
        object.__setattr__(self, "max_thrust_n", self.mass_kg * G_M_S2 / self.hover_thrust)

    def to_newtons(self, u: float) -> float:
        """Collective thrust (N) for a normalized command ``u`` (clamped to 0..1)."""
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        return self.max_thrust_n * u

    def to_normalized(self, thrust_n: float) -> float:
        """Normalized command in 0..1 for a collective thrust (N), clamped."""
        r = thrust_n / self.max_thrust_n
        return 0.0 if r <= 0.0 else (1.0 if r >= 1.0 else r)
