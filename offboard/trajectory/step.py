"""A position step, to measure the closed loop's response time."""

from __future__ import annotations

from collections.abc import Sequence

from offboard.trajectory.base import Trajectory, finite, non_negative, positive, vec3
from offboard.types import Reference


class Step(Trajectory):
    """At rest at ``start_m``; from ``step_time_s`` on, at rest at ``start_m + offset_m``.

    A true step: the position jumps and every derivative stays zero, so the controller
    gets no feed-forward and the response shows its feedback bandwidth.

    Args:
        start_m: NED position before the step [m].
        offset_m: NED displacement applied at the step [m].
        step_time_s: time of the step [s], 0 <= step_time_s <= duration_s.
        duration_s: total length [s].
        yaw_rad: heading throughout [rad].
    """

    def __init__(
        self,
        start_m: Sequence[float],
        offset_m: Sequence[float],
        step_time_s: float,
        duration_s: float,
        yaw_rad: float = 0.0,
    ) -> None:
        self.start_m = vec3(start_m, "start_m")
        self.offset_m = vec3(offset_m, "offset_m")
        self.duration_s = positive(duration_s, "duration_s", "s")
        self.step_time_s = non_negative(step_time_s, "step_time_s", "s")
        if self.step_time_s > self.duration_s:
            raise ValueError(
                f"step_time_s = {self.step_time_s:g} s must be <= duration_s = "
                f"{self.duration_s:g} s"
            )
        self.yaw_rad = finite(yaw_rad, "yaw_rad", "rad")
        self.stepped_m = (
            self.start_m[0] + self.offset_m[0],
            self.start_m[1] + self.offset_m[1],
            self.start_m[2] + self.offset_m[2],
        )

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        position = self.stepped_m if tau_s >= self.step_time_s else self.start_m
        return Reference(t_s, position, yaw_rad=self.yaw_rad)

    def __repr__(self) -> str:
        return (
            f"Step(start_m={self.start_m}, offset_m={self.offset_m}, "
            f"step_time_s={self.step_time_s:g}, duration_s={self.duration_s:g})"
        )
