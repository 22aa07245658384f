"""Geofence: a box or a vertical cylinder in the local NED frame, checked on the whole
trajectory before flight and on every state in flight (a breach commands the
autopilot's hold; ``offboard/companion/flight.py``).

A fence has a margin: a trajectory must stay ``margin_m`` inside it (room for the
tracking error), while the in-flight check trips only at the fence itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from offboard.config.schema import REQUIRED, VEC3, ConfigError, Field, read_table
from offboard.trajectory import Trajectory
from offboard.types import Vec3


@dataclass(frozen=True, slots=True)
class Breach:
    """Where and how a position leaves the fence."""

    t_s: float
    position_m: Vec3
    reason: str


@dataclass(frozen=True, slots=True)
class Geofence:
    """``kind`` "box": ``min_m``/``max_m`` corners (NED); "cylinder": ``center_m`` (north,
    east; down ignored), ``radius_m``, and altitude limits from ``min_m[2]``/``max_m[2]``
    (NED down, so the ceiling is the most negative). ``margin_m`` applies to the
    pre-flight trajectory check."""

    kind: str
    min_m: Vec3
    max_m: Vec3
    center_m: Vec3 = (0.0, 0.0, 0.0)
    radius_m: float = 0.0
    margin_m: float = 1.0

    def violation(self, p: Vec3, margin_m: float = 0.0) -> str | None:
        """Why ``p`` is outside the fence shrunk by ``margin_m``, or None if inside."""
        if self.kind == "cylinder":
            r = math.hypot(p[0] - self.center_m[0], p[1] - self.center_m[1])
            if r > self.radius_m - margin_m:
                return (f"{r:.2f} m from the fence centre, radius {self.radius_m:.2f} m"
                        + (f" less {margin_m:.2f} m margin" if margin_m else ""))
            axes: tuple[int, ...] = (2,)
        else:
            axes = (0, 1, 2)
        names = ("north", "east", "down")
        for i in axes:
            if p[i] < self.min_m[i] + margin_m:
                return f"{names[i]} {p[i]:.2f} m below the fence's {self.min_m[i]:.2f} m"
            if p[i] > self.max_m[i] - margin_m:
                return f"{names[i]} {p[i]:.2f} m beyond the fence's {self.max_m[i]:.2f} m"
        return None

    def check_trajectory(self, trajectory: Trajectory, dt_s: float = 0.02) -> Breach | None:
        """First sample of ``trajectory`` that leaves the fence less its margin."""
        n = int(math.ceil(trajectory.duration_s / dt_s))
        for k in range(n + 1):
            t = min(k * dt_s, trajectory.duration_s)
            p = trajectory.sample(t).position_m
            why = self.violation(p, self.margin_m)
            if why is not None:
                return Breach(t, p, why)
        return None


GEOFENCE_FIELDS = (
    Field("kind", str, REQUIRED, choices=("box", "cylinder"), doc="fence shape"),
    Field("min_m", VEC3, (-1e4, -1e4, -1e4), -1e5, 1e5, "m", doc="NED lower corner"),
    Field("max_m", VEC3, (1e4, 1e4, 0.0), -1e5, 1e5, "m", doc="NED upper corner"),
    Field("center_m", VEC3, (0.0, 0.0, 0.0), -1e5, 1e5, "m", doc="cylinder axis (N, E)"),
    Field("radius_m", float, 0.0, 0.0, 1e5, "m", doc="cylinder radius"),
    Field("margin_m", float, 1.0, 0.0, 100.0, "m", doc="trajectory clearance"),
)


def geofence_from_table(table: Any, file: str, where: str = "geofence") -> Geofence:
    """Build a fence from a profile's ``[geofence]`` table; ConfigError on bad input."""
    v = read_table(table, GEOFENCE_FIELDS, where, file)
    for i, axis in enumerate("ned"):
        if v["kind"] == "cylinder" and i < 2:
            continue  # a cylinder's horizontal extent is centre and radius
        if v["min_m"][i] >= v["max_m"][i]:
            raise ConfigError(file, f"{where}.min_m[{i}] ({axis}) = {v['min_m'][i]} must be "
                              f"below {where}.max_m[{i}] = {v['max_m'][i]}", f"{where}.min_m")
    if v["kind"] == "cylinder" and v["radius_m"] <= v["margin_m"]:
        raise ConfigError(file, f"{where}.radius_m = {v['radius_m']} must exceed "
                          f"{where}.margin_m = {v['margin_m']} m", f"{where}.radius_m")
    return Geofence(**v)
