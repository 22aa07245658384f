"""Reference trajectories: NED position with derivatives up to snap, and heading.

Imports nothing of the project but ``offboard.types`` (DESIGN.md: ``control`` and
``trajectory`` are leaves). Every trajectory samples in a few microseconds with plain
float math and clamps outside ``0 .. duration_s`` (see ``Trajectory``).
"""

from offboard.trajectory.base import Trajectory
from offboard.trajectory.circle import Circle
from offboard.trajectory.factory import BUILDERS, DIRECTIONS, build_trajectory
from offboard.trajectory.feasibility import Limits, check_feasibility, tilt_rad
from offboard.trajectory.hover import Hover
from offboard.trajectory.polynomial import (
    PiecewisePolynomial,
    build_waypoint_trajectory,
    min_snap_coefficients,
)
from offboard.trajectory.shapes import Figure8, Helix, Polyline
from offboard.trajectory.smoothstep import smoothstep7
from offboard.trajectory.step import Step
from offboard.trajectory.yaw import (
    YAW_MODES,
    AlongVelocity,
    FixedYaw,
    PointAt,
    YawMode,
    with_yaw,
)

__all__ = [
    "BUILDERS",
    "DIRECTIONS",
    "YAW_MODES",
    "AlongVelocity",
    "Circle",
    "Figure8",
    "FixedYaw",
    "Helix",
    "Hover",
    "Limits",
    "PiecewisePolynomial",
    "PointAt",
    "Polyline",
    "Step",
    "Trajectory",
    "YawMode",
    "build_trajectory",
    "build_waypoint_trajectory",
    "check_feasibility",
    "min_snap_coefficients",
    "smoothstep7",
    "tilt_rad",
    "with_yaw",
]
