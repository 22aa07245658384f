"""Reference trajectories: NED position with derivatives up to snap, and heading.

Imports nothing of the project but ``offboard.types`` (DESIGN.md: ``control`` and
``trajectory`` are leaves). Every trajectory samples in a few microseconds with plain
float math and clamps outside ``0 .. duration_s`` (see ``Trajectory``).
"""

from offboard.trajectory.base import Trajectory
from offboard.trajectory.circle import Circle
from offboard.trajectory.factory import BUILDERS, DIRECTIONS, build_trajectory
from offboard.trajectory.hover import Hover
from offboard.trajectory.smoothstep import smoothstep7
from offboard.trajectory.step import Step

__all__ = [
    "BUILDERS",
    "DIRECTIONS",
    "Circle",
    "Hover",
    "Step",
    "Trajectory",
    "build_trajectory",
    "smoothstep7",
]
