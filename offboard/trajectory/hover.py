"""Hold a fixed NED position and heading."""

from __future__ import annotations

from collections.abc import Sequence

from offboard.trajectory.base import Trajectory, finite, positive, vec3
from offboard.types import Reference


class Hover(Trajectory):
    """Stay at ``position_m`` (NED [m]) with heading ``yaw_rad`` [rad] for ``duration_s``."""

    def __init__(
        self, position_m: Sequence[float], duration_s: float, yaw_rad: float = 0.0
    ) -> None:
        self.position_m = vec3(position_m, "position_m")
        self.duration_s = positive(duration_s, "duration_s", "s")
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, self.position_m, yaw_rad=self.yaw_rad)

    def __repr__(self) -> str:
        return f"Hover(position_m={self.position_m}, duration_s={self.duration_s:g})"
