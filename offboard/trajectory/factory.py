"""Build a trajectory from a config table (the ``[trajectory]`` table of a profile).

The table uses the user-facing keys of a mission profile: SI units in the key names,
degrees only where the key says ``_deg``, and ``direction = "ccw" | "cw"``. Ranges and
unknown keys are checked by the profile loader (``offboard.config.profile``) before this runs;
the moving types take ``yaw_mode = "fixed" | "velocity" | "point"`` (with ``yaw_deg``
the fixed or fallback heading and ``yaw_target_m`` the NED point to face);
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
from offboard.trajectory.feasibility import G_M_S2, Limits
from offboard.trajectory.hover import Hover
from offboard.trajectory.polynomial import build_waypoint_trajectory
from offboard.trajectory.shapes import Figure8, Helix, Polyline
from offboard.trajectory.step import Step
from offboard.trajectory.yaw import FixedYaw, with_yaw, yaw_mode_from_keys

DIRECTIONS = ("ccw", "cw")
"""Allowed ``direction`` values of a circle, as seen from above."""


def _yawed(trajectory: Trajectory, spec: Mapping[str, Any]) -> Trajectory:
    """``trajectory`` with the heading of the keys ``yaw_mode``, ``yaw_deg``,
    ``yaw_target_m`` ("fixed" keeps the constructor's own fixed heading)."""
    mode = yaw_mode_from_keys(
        spec.get("yaw_mode", "fixed"), spec.get("yaw_deg", 0.0), spec.get("yaw_target_m")
    )
    return trajectory if isinstance(mode, FixedYaw) else with_yaw(trajectory, mode)


def _hover(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    return Hover(
        spec["position_m"], spec["duration_s"], yaw_rad=math.radians(spec.get("yaw_deg", 0.0))
    )


def _clockwise(spec: Mapping[str, Any]) -> bool:
    direction = spec.get("direction", "ccw")
    if direction not in DIRECTIONS:
        raise ValueError(f"direction = {direction!r} is not one of 'ccw', 'cw'")
    return direction == "cw"


def _circle(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    clockwise = _clockwise(spec)
    return _yawed(Circle(
        spec["center_m"],
        spec["radius_m"],
        spec["speed_m_s"],
        spec["ramp_s"],
        spec["cruise_s"],
        start_angle_rad=math.radians(spec.get("start_angle_deg", 0.0)),
        clockwise=clockwise,
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
        settle_s=spec.get("settle_s", 1.0),
    ), spec)


def _figure8(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    return _yawed(Figure8(
        spec["center_m"],
        spec["half_length_m"],
        spec["half_width_m"],
        spec["speed_m_s"],
        spec["ramp_s"],
        spec["cruise_s"],
        axis_deg=spec.get("axis_deg", 0.0),
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
        settle_s=spec.get("settle_s", 1.0),
    ), spec)


def _helix(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    clockwise = _clockwise(spec)
    return _yawed(Helix(
        spec["center_m"],
        spec["radius_m"],
        spec["speed_m_s"],
        spec["climb_m_s"],
        spec["ramp_s"],
        spec["cruise_s"],
        start_angle_rad=math.radians(spec.get("start_angle_deg", 0.0)),
        clockwise=clockwise,
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
        settle_s=spec.get("settle_s", 1.0),
    ), spec)


def _polyline(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    corner = spec.get("corner_accel_m_s2")
    if corner is None:
        # Level corners at the acceleration and tilt limits, whichever binds first.
        tilt_accel = G_M_S2 * math.tan(math.radians(limits.max_tilt_deg))
        corner = min(limits.max_accel_m_s2, tilt_accel)
    return _yawed(Polyline(
        spec["waypoints_m"],
        spec["speed_m_s"],
        spec["ramp_s"],
        corner,
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
        settle_s=spec.get("settle_s", 1.0),
    ), spec)


def _waypoints(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    mode = yaw_mode_from_keys(
        spec.get("yaw_mode", "fixed"), spec.get("yaw_deg", 0.0), spec.get("yaw_target_m")
    )
    return build_waypoint_trajectory(spec["waypoints_m"], spec["speeds_m_s"], limits, mode)


def _step(spec: Mapping[str, Any], limits: Limits) -> Trajectory:
    return Step(
        spec["start_m"],
        spec["offset_m"],
        spec["step_time_s"],
        spec["duration_s"],
        yaw_rad=math.radians(spec.get("yaw_deg", 0.0)),
    )


BUILDERS: Mapping[str, Callable[[Mapping[str, Any], Limits], Trajectory]] = {
    "hover": _hover,
    "circle": _circle,
    "step": _step,
    "figure8": _figure8,
    "helix": _helix,
    "polyline": _polyline,
    "waypoints": _waypoints,
}
"""Trajectory ``type`` name -> builder taking the table and the flight limits."""


def build_trajectory(
    spec: Mapping[str, Any], where: str = "trajectory", limits: Limits | None = None
) -> Trajectory:
    """The trajectory described by ``spec`` (a table with a ``type`` key).

    ``where`` is the table's dotted path used in messages; ``limits`` (default
    ``Limits()``) bounds the time allocation of "waypoints" and the default corner
    acceleration of "polyline". Raises ValueError, e.g.
    ``"trajectory.step_time_s = 9 s must be <= duration_s = 8 s"``.
    """
    kind = spec.get("type")
    builder = BUILDERS.get(kind) if isinstance(kind, str) else None
    if builder is None:
        allowed = ", ".join(repr(name) for name in BUILDERS)
        raise ValueError(f"{where}.type = {kind!r} is not one of {allowed}")
    try:
        return builder(spec, Limits() if limits is None else limits)
    except KeyError as exc:
        raise ValueError(f"missing required key '{where}.{exc.args[0]}'") from None
    except (TypeError, ValueError) as exc:
        # Constructor messages start with the argument name, which is the table key.
        raise ValueError(f"{where}.{exc}") from exc
