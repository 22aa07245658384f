"""Build a trajectory from a config table (the ``[trajectory]`` table of a profile).

The table uses the user-facing keys of a mission profile: SI units in the key names,
degrees only where the key says ``_deg``, and ``direction = "ccw" | "cw"``. Ranges and
unknown keys are checked by the profile loader (``offboard.profile``) before this runs;
this module only maps keys to constructor arguments and reports what is still wrong
(an unknown ``type``, a missing key, a cross-key conflict) as ValueError with the dotted
key, so the caller can add the file name.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from offboard.trajectory.base import Trajectory
from offboard.trajectory.circle import Circle
from offboard.trajectory.hover import Hover
from offboard.trajectory.step import Step

DIRECTIONS = ("ccw", "cw")
"""Allowed ``direction`` values of a circle, as seen from above."""


def _hover(spec: Mapping[str, Any]) -> Trajectory:
    return Hover(
        spec["position_m"], spec["duration_s"], yaw_rad=math.radians(spec.get("yaw_deg", 0.0))
    )


def _circle(spec: Mapping[str, Any]) -> Trajectory:
    direction = spec.get("direction", "ccw")
    if direction not in DIRECTIONS:
        raise ValueError(f"direction = {direction!r} is not one of 'ccw', 'cw'")
    return Circle(
        spec["center_m"],
        spec["radius_m"],
        spec["speed_m_s"],
        spec["ramp_s"],
        spec["cruise_s"],
        start_angle_rad=math.radians(spec.get("start_angle_deg", 0.0)),
        clockwise=direction == "cw",
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
        settle_s=spec.get("settle_s", 1.0),
    )


def _step(spec: Mapping[str, Any]) -> Trajectory:
    return Step(
        spec["start_m"],
        spec["offset_m"],
        spec["step_time_s"],
        spec["duration_s"],
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
    )


BUILDERS: Mapping[str, Callable[[Mapping[str, Any]], Trajectory]] = {
    "hover": _hover,
    "circle": _circle,
    "step": _step,
}
"""Trajectory ``type`` name -> builder taking the table."""


def build_trajectory(spec: Mapping[str, Any], where: str = "trajectory") -> Trajectory:
    """The trajectory described by ``spec`` (a table with a ``type`` key).

    ``where`` is the table's dotted path used in messages. Raises ValueError, e.g.
    ``"trajectory.step_time_s = 9 s must be <= duration_s = 8 s"``.
    """
    kind = spec.get("type")
    builder = BUILDERS.get(kind) if isinstance(kind, str) else None
    if builder is None:
        allowed = ", ".join(repr(name) for name in BUILDERS)
        raise ValueError(f"{where}.type = {kind!r} is not one of {allowed}")
    try:
        return builder(spec)
    except KeyError as exc:
        raise ValueError(f"missing required key '{where}.{exc.args[0]}'") from None
    except (TypeError, ValueError) as exc:
        # Constructor messages start with the argument name, which is the table key.
        raise ValueError(f"{where}.{exc}") from exc
