"""The trajectory interface: a reference sampled at any time, clamped at both ends.

A trajectory is defined on ``0 <= t_s <= duration_s``. Before 0 it returns its t = 0
sample; after ``duration_s`` it holds its final position and yaw with every derivative
zero, so a controller that keeps sampling after the end hovers where the mission ended.
The returned ``Reference.t_s`` is always the time that was asked for.

Subclasses implement ``_evaluate`` with plain float math: the outer loop samples at
250 Hz inside a closed loop that must run at >= 10x real time, so a sample has a budget
of a few microseconds (no numpy per call).

Constructors raise ValueError for invalid arguments with messages that start with the
argument's name (``"radius_m = -3 must be > 0"``), so that ``build_trajectory`` can
prefix the config table and report a dotted key.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import cached_property

from offboard.types import Reference, Vec3


class Trajectory(ABC):
    """A time-parametrized reference: NED position and derivatives to snap, and yaw.

    Attributes:
        duration_s: length of the defined part [s]; sampling past it holds the end.
    """

    duration_s: float

    def sample(self, t_s: float) -> Reference:
        """The reference at time ``t_s`` [s] since the start of the trajectory."""
        if t_s < 0.0:
            return self._evaluate(t_s, 0.0)
        if t_s > self.duration_s:
            end = self._end
            return Reference(t_s, end.position_m, yaw_rad=end.yaw_rad)
        return self._evaluate(t_s, t_s)

    @abstractmethod
    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        """The reference at ``tau_s`` in [0, duration_s], stamped with ``t_s``."""

    @property
    def start_position_m(self) -> Vec3:
        """NED position at t = 0 [m]: where the vehicle should be when it starts."""
        return self._evaluate(0.0, 0.0).position_m

    @property
    def end_position_m(self) -> Vec3:
        """NED position held after ``duration_s`` [m]."""
        return self._end.position_m

    @cached_property
    def _end(self) -> Reference:
        return self._evaluate(self.duration_s, self.duration_s)


def vec3(value: Sequence[float], name: str) -> Vec3:
    """``value`` as a tuple of 3 finite floats, or ValueError naming ``name``."""
    try:
        x, y, z = (float(component) for component in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} must be 3 numbers") from None
    if not all(map(math.isfinite, (x, y, z))):
        raise ValueError(f"{name} = {value!r} must be finite")
    return (x, y, z)


def positive(value: float, name: str, unit: str) -> float:
    """``value`` as a finite float > 0, or ValueError naming ``name``."""
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} = {value:g} {unit} must be > 0")
    return value


def non_negative(value: float, name: str, unit: str) -> float:
    """``value`` as a finite float >= 0, or ValueError naming ``name``."""
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} = {value:g} {unit} must be >= 0")
    return value


def finite(value: float, name: str, unit: str) -> float:
    """``value`` as a finite float, or ValueError naming ``name``."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} = {value:g} {unit} must be finite")
    return value
