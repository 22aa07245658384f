"""The drag the track is checked against: given, assumed, or measured in flight.

A drag nobody gave is not taken as none. The feasibility check then assumes a
conservative drag for a multirotor of the airframe's mass, ``c = 0.07 m^(2/3)`` N s^2/m^2
(area grows as mass^(2/3)): the two simulated quadrotors the project flies, measured,
have about that much (ArduCopter SITL's 3 kg quad 27.8 N at 14.3 m/s, an equivalent
0.136 N s^2/m^2 = 0.065 x 3^(2/3); PX4 SIH's 1 kg quad 1 N s/m, 0.07 N s^2/m^2 at
14.3 m/s); real quadrotors of those masses have less (a 1.5 kg quad about 0.03-0.05),
so the assumption slows or refuses rather than saturates.

Whatever was given or assumed, the take-off transfer measures it: along the horizontal
velocity, near the transfer's peak speed, the observer's lumped disturbance ``d_f`` is the
drag (``D = -d_f . v / |v|``, N). :class:`TransferDrag` keeps those samples and turns them
into the model the track is re-checked with: the given model's shape scaled by the median
of measured / modelled (one speed cannot tell a linear from a quadratic drag); with no
model given, a quadratic drag (the larger of the two beyond the transfer's speed).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

from offboard.control.translational import Drag
from offboard.types import Vec3

ASSUMED_DRAG_N_S2_M2_PER_KG23 = 0.07
"""Conservative quadratic drag [N s^2/m^2] per kg^(2/3) of mass (module docstring)."""
MIN_SAMPLES = 50
"""Samples (at the loop's rate) near the transfer's peak speed for a measurement."""


def assumed_drag_n_s2_m2(mass_kg: float) -> float:
    """The conservative quadratic drag [N s^2/m^2] assumed for a ``mass_kg`` multirotor."""
    return ASSUMED_DRAG_N_S2_M2_PER_KG23 * mass_kg ** (2.0 / 3.0)


@dataclass(frozen=True, slots=True)
class DragModel(Drag):
    """The observers' drag model (``translational.Drag``: ``|D| = (k + c |v|) |v|``) and
    where it came from, for the feasibility check and the flight's summary."""

    source: str = "given"  # given / assumed / measured
    detail: str = ""

    def magnitude_n(self, speed_m_s: float) -> float:
        """``|D|`` [N] at ``speed_m_s``."""
        return (self.linear_n_s_m + self.quadratic_n_s2_m2 * speed_m_s) * speed_m_s

    def describe(self) -> str:
        terms = []
        if self.linear_n_s_m:
            terms.append(f"{self.linear_n_s_m:.3g} N s/m")
        if self.quadratic_n_s2_m2:
            terms.append(f"{self.quadratic_n_s2_m2:.3g} N s^2/m^2")
        what = " + ".join(terms) if terms else "none"
        return f"{self.source} drag {what}" + (f" ({self.detail})" if self.detail else "")


class TransferDrag:
    """Drag samples of the take-off transfer at ``min_speed_m_s`` or more (horizontal)."""

    def __init__(self, min_speed_m_s: float) -> None:
        self.min_speed_m_s = min_speed_m_s
        self.speed_m_s: list[float] = []
        self.drag_n: list[float] = []

    def add(self, velocity_m_s: Vec3, disturbance_force_n: Vec3) -> None:
        vx, vy = velocity_m_s[0], velocity_m_s[1]
        speed = math.hypot(vx, vy)
        if speed < self.min_speed_m_s:
            return
        self.speed_m_s.append(speed)
        self.drag_n.append(-(disturbance_force_n[0] * vx + disturbance_force_n[1] * vy) / speed)

    def __len__(self) -> int:
        return len(self.drag_n)

    def model(self, given: DragModel | None) -> DragModel | None:
        """The measured model (module docstring); None with fewer than MIN_SAMPLES."""
        if len(self) < MIN_SAMPLES:
            return None
        v = statistics.median(self.speed_m_s)
        d = statistics.median(self.drag_n)
        seen = f"{d:.2f} N at {v:.1f} m/s, median of {len(self)} samples"
        if given is not None and given.magnitude_n(v) > 0.0:
            scale = max(0.0, statistics.median(
                dn / given.magnitude_n(s) for s, dn in zip(self.speed_m_s, self.drag_n,
                                                        strict=True)))
            return DragModel(given.linear_n_s_m * scale, given.quadratic_n_s2_m2 * scale,
                             "measured", f"{seen}: {scale:.2f} x the {given.source} model")
        c = max(0.0, statistics.median(dn / (s * s) for s, dn in zip(self.speed_m_s,
                                                                      self.drag_n,
                                                                      strict=True)))
        return DragModel(0.0, c, "measured", f"{seen}, taken as quadratic")
