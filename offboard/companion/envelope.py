"""The envelope guard: what ends our legs in flight, however well the pre-flight
feasibility check thought of them.

Fed once per control tick (``EnvelopeGuard.update``) with the sample's time, the reference,
the state flown and the thrust commanded; it returns the reason the flight must stop, or
None. Three conditions (limits from the profile's ``[envelope]``,
``offboard.config.profile.Envelope``):

- the tracking error (distance from the reference) beyond ``max_tracking_error_m``;
- the thrust commanded at the vehicle's maximum (normalized 1.0) for ``saturation_s``
  without a break: the reference asks for more than the vehicle has, and the error will
  grow;
- ground contact: the vehicle ``ground_contact_m`` or more below the reference, not moving
  vertically (< ``GROUND_STILL_M_S``) for ``GROUND_CONTACT_S`` while the reference does not
  descend (< ``GROUND_STILL_M_S``): something holds it down. A climb the vehicle cannot
  follow moves it, and a descent it follows is the reference's own.

Time is the samples' own (the vehicle's clock), as the control loop's.
"""

from __future__ import annotations

import math

from offboard.config.profile import Envelope
from offboard.types import VehicleState

SATURATED = 0.999
"""Normalized thrust at or above which the command counts as saturated."""
GROUND_STILL_M_S = 0.2
"""Vertical speed below which vehicle or reference count as not moving vertically (m/s)."""
GROUND_CONTACT_S = 0.3
"""How long the vehicle must sit below the reference, still, to count as held (s)."""


class EnvelopeGuard:
    def __init__(self, envelope: Envelope) -> None:
        self.envelope = envelope
        self.reset()

    def reset(self) -> None:
        """Forget the running conditions (at the start of each leg)."""
        self._saturated_since: float | None = None
        self._held_since: float | None = None

    def update(self, t_s: float, ref_position_m, ref_velocity_m_s, state: VehicleState,
               thrust_normalized: float) -> str | None:
        """The reason to stop, or None. ``t_s``: the sample's time (s); positions NED (m)."""
        env = self.envelope
        if not env.enabled:
            return None
        p = state.position_m
        error = math.dist(ref_position_m, p)
        if error > env.max_tracking_error_m:
            return (f"tracking error {error:.2f} m beyond {env.max_tracking_error_m:g} m")
        if thrust_normalized >= SATURATED:
            if self._saturated_since is None:
                self._saturated_since = t_s
            elif t_s - self._saturated_since >= env.saturation_s:
                return (f"thrust at its maximum for {t_s - self._saturated_since:.1f} s "
                        f"(error {error:.2f} m)")
        else:
            self._saturated_since = None
        below_m = p[2] - ref_position_m[2]  # NED: positive when below the reference
        if below_m >= env.ground_contact_m and abs(state.velocity_m_s[2]) < GROUND_STILL_M_S \
                and ref_velocity_m_s[2] < GROUND_STILL_M_S:
            if self._held_since is None:
                self._held_since = t_s
            elif t_s - self._held_since >= GROUND_CONTACT_S:
                return (f"ground contact: {below_m:.2f} m below the reference, not moving "
                        "vertically")
        else:
            self._held_since = None
        return None
