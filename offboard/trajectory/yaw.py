"""Heading modes laid over any trajectory: fixed, along the velocity, towards a point.

``with_yaw(trajectory, mode)`` returns a trajectory with the same position and
derivatives and the heading of ``mode`` (yaw measured from north towards east, NED):

``FixedYaw(yaw_deg)``
    constant heading, yaw rate and acceleration zero.
``AlongVelocity(min_speed_m_s)``
    ``yaw = atan2(v_e, v_n)``: the nose follows the horizontal velocity.
``PointAt(target_m, min_distance_m)``
    ``yaw = atan2(T_e - p_e, T_n - p_n)``: the nose points at a NED location.

Both bearing modes are ``yaw = atan2(y, x)`` of a horizontal vector ``(x, y)`` whose
first two derivatives come from the trajectory's (velocity mode: ``(v, a, j)``; point
mode: ``(T - p, -v, -a)``). With ``D = x^2 + y^2`` and ``N = x y' - y x'``::

    yaw'  = N / D
    yaw'' = (N' D - N D') / D^2,   N' = x y'' - y x'',   D' = 2 (x x' + y y')

The heading is undefined when ``(x, y)`` vanishes (at rest; over the target), so below
the threshold it is held, rate and acceleration zero: at the value it had when the
vector last dropped below the threshold, or, before it first rises above it (standing
at the start), at the value it will have then, so the vehicle turns before it moves, not
as it starts. If it never rises above the threshold the heading is ``fallback_yaw_deg``.

``atan2`` wraps at +-pi; the yaw returned is unwrapped (continuous, possibly beyond
+-pi after turns), because a controller that differentiates or tracks it must not see
a 2 pi jump. Unwrapping needs the history, so construction samples the heading on a
grid once (every ``_GRID_S``) and each sample picks the ``2 pi k`` branch nearest the
grid value at that time; the per-sample cost stays a few float operations.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from offboard.trajectory.base import Trajectory, finite, positive, vec3
from offboard.types import Reference, Vec3

_GRID_S = 0.005  # heading grid for unwrapping [s]; yaw moves < 0.3 rad per step at 50 rad/s
_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


@dataclass(frozen=True)
class FixedYaw:
    """Constant heading ``yaw_deg`` [deg] from north towards east."""

    yaw_deg: float = 0.0


@dataclass(frozen=True)
class AlongVelocity:
    """Heading along the horizontal velocity; held below ``min_speed_m_s`` [m/s]."""

    min_speed_m_s: float = 1.0
    fallback_yaw_deg: float = 0.0
    """Heading [deg] if the horizontal speed never reaches ``min_speed_m_s``."""


@dataclass(frozen=True)
class PointAt:
    """Heading towards ``target_m`` (NED [m]); held within ``min_distance_m`` [m] of it
    horizontally."""

    target_m: Vec3
    min_distance_m: float = 0.5
    fallback_yaw_deg: float = 0.0
    """Heading [deg] if the vehicle never is ``min_distance_m`` away from the target."""


YawMode = FixedYaw | AlongVelocity | PointAt
"""One of the heading modes."""


def with_yaw(trajectory: Trajectory, mode: YawMode) -> Trajectory:
    """``trajectory`` with the heading of ``mode`` (its own heading is discarded)."""
    if isinstance(mode, FixedYaw):
        return _FixedYawTrajectory(trajectory, mode)
    if isinstance(mode, AlongVelocity | PointAt):
        return _BearingYawTrajectory(trajectory, mode)
    raise ValueError(f"yaw = {mode!r} is not a FixedYaw, AlongVelocity or PointAt")


Parts = tuple[Vec3, Vec3, Vec3, Vec3, Vec3]
"""Position, velocity, acceleration, jerk and snap: a ``Reference`` without its time and
heading. The generators of this package expose ``_parts(tau_s) -> Parts`` so that a yaw
wrapper builds one ``Reference`` per sample, not two (a frozen dataclass costs ~2 us)."""


def inner_parts(trajectory: Trajectory) -> Callable[[float], Parts]:
    """``tau_s -> Parts`` of ``trajectory``: its ``_parts`` when it has one."""
    parts = getattr(trajectory, "_parts", None)
    if parts is not None:
        return parts

    def from_reference(tau_s: float) -> Parts:
        r = trajectory._evaluate(tau_s, tau_s)
        return r.position_m, r.velocity_m_s, r.acceleration_m_s2, r.jerk_m_s3, r.snap_m_s4

    return from_reference


class _FixedYawTrajectory(Trajectory):
    def __init__(self, inner: Trajectory, mode: FixedYaw) -> None:
        self.inner = inner
        self.mode = mode
        self.duration_s = inner.duration_s
        self._inner_parts = inner_parts(inner)
        self._yaw_rad = math.radians(finite(mode.yaw_deg, "yaw_deg", "deg"))

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, *self._inner_parts(tau_s), self._yaw_rad, 0.0, 0.0)

    def __repr__(self) -> str:
        return f"with_yaw({self.inner!r}, {self.mode!r})"


class _BearingYawTrajectory(Trajectory):
    def __init__(self, inner: Trajectory, mode: AlongVelocity | PointAt) -> None:
        self.inner = inner
        self.mode = mode
        self.duration_s = inner.duration_s
        self._inner_parts = inner_parts(inner)
        if isinstance(mode, AlongVelocity):
            self._point = False
            self._target: Vec3 = (0.0, 0.0, 0.0)
            threshold = positive(mode.min_speed_m_s, "min_speed_m_s", "m/s")
        else:
            self._point = True
            self._target = vec3(mode.target_m, "target_m")
            threshold = positive(mode.min_distance_m, "min_distance_m", "m")
        self._threshold_sq = threshold * threshold
        fallback = math.radians(finite(mode.fallback_yaw_deg, "fallback_yaw_deg", "deg"))
        self._build_grid(fallback)

    def _vector(self, r: Reference) -> tuple[float, float, float, float, float, float]:
        """(x, y, x', y', x'', y''): the horizontal vector whose bearing is the yaw."""
        if self._point:
            tn, te, _ = self._target
            pn, pe, _ = r.position_m
            vn, ve, _ = r.velocity_m_s
            an, ae, _ = r.acceleration_m_s2
            return tn - pn, te - pe, -vn, -ve, -an, -ae
        vn, ve, _ = r.velocity_m_s
        an, ae, _ = r.acceleration_m_s2
        jn, je, _ = r.jerk_m_s3
        return vn, ve, an, ae, jn, je

    def _norm_sq(self, tau_s: float) -> float:
        x, y, *_ = self._vector(self.inner._evaluate(tau_s, tau_s))
        return x * x + y * y

    def _build_grid(self, fallback: float) -> None:
        # Wrapped bearing on a grid, unwrapped in time order, with hold intervals found
        # by bisection where the vector crosses the threshold.
        n = max(2, math.ceil(self.duration_s / _GRID_S))
        times = [self.duration_s * i / n for i in range(n + 1)]
        valid, wrapped = [], []
        for t in times:
            x, y, *_ = self._vector(self.inner._evaluate(t, t))
            valid.append(x * x + y * y >= self._threshold_sq)
            wrapped.append(math.atan2(y, x))
        # Exact crossing times and bearings there.
        crossings = []  # (time, bearing wrapped, entering hold?)
        for i in range(n):
            if valid[i] != valid[i + 1]:
                t_c = self._crossing(times[i], times[i + 1], valid[i])
                x, y, *_ = self._vector(self.inner._evaluate(t_c, t_c))
                crossings.append((t_c, math.atan2(y, x), valid[i]))
        grid: list[float] = []
        holds: list[tuple[float, float]] = []  # (start time, held yaw), sorted
        previous: float | None = None
        crossing_index = 0
        for i, t in enumerate(times):
            # Crossings between the previous grid point and this one, in order.
            while crossing_index < len(crossings) and crossings[crossing_index][0] <= t:
                t_c, bearing, entering = crossings[crossing_index]
                previous = bearing if previous is None else _nearest_branch(bearing, previous)
                if entering:
                    holds.append((t_c, previous))
                crossing_index += 1
            if valid[i]:
                previous = (
                    wrapped[i] if previous is None else _nearest_branch(wrapped[i], previous)
                )
                grid.append(previous)
            else:
                grid.append(math.nan)  # filled below
        # Standing still at the start: hold the bearing the vector has when it first
        # rises above the threshold (the first crossing is then an exit from the hold).
        if not valid[0]:
            initial = crossings[0][1] if crossings else fallback
            holds.insert(0, (-math.inf, initial))
        else:
            initial = wrapped[0]
        held = initial
        hold_iter = 0
        for i, t in enumerate(times):
            while hold_iter < len(holds) and holds[hold_iter][0] <= t:
                held = holds[hold_iter][1]
                hold_iter += 1
            if math.isnan(grid[i]):
                grid[i] = held
        if not holds:
            holds.append((-math.inf, initial))
        self._grid = grid
        self._inv_grid_step = n / self.duration_s
        self._hold_starts = [start for start, _ in holds]
        self._hold_yaws = [yaw for _, yaw in holds]

    def _crossing(self, lo: float, hi: float, lo_valid: bool) -> float:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if (self._norm_sq(mid) >= self._threshold_sq) == lo_valid:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        position, velocity, acceleration, jerk, snap = self._inner_parts(tau_s)
        # _vector, inlined: this runs at the control rate.
        if self._point:
            tn, te, _ = self._target
            pn, pe, _ = position
            vn, ve, _ = velocity
            an, ae, _ = acceleration
            x, y, x1, y1, x2, y2 = tn - pn, te - pe, -vn, -ve, -an, -ae
        else:
            x, y, _ = velocity
            x1, y1, _ = acceleration
            x2, y2, _ = jerk
        d = x * x + y * y
        if d < self._threshold_sq:
            i = bisect.bisect_right(self._hold_starts, tau_s + 1e-9) - 1
            yaw, rate, accel = self._hold_yaws[i if i > 0 else 0], 0.0, 0.0
        else:
            grid = self._grid
            index = int(tau_s * self._inv_grid_step + 0.5)
            near = grid[index if index < len(grid) else -1]
            yaw = math.atan2(y, x)
            yaw += _TWO_PI * round((near - yaw) * _INV_TWO_PI)
            num = x * y1 - y * x1
            rate = num / d
            accel = ((x * y2 - y * x2) * d - 2.0 * num * (x * x1 + y * y1)) / (d * d)
        return Reference(t_s, position, velocity, acceleration, jerk, snap, yaw, rate, accel)

    def __repr__(self) -> str:
        return f"with_yaw({self.inner!r}, {self.mode!r})"


def _nearest_branch(angle: float, reference: float) -> float:
    """``angle + 2 pi k`` closest to ``reference``."""
    return angle + _TWO_PI * round((reference - angle) / _TWO_PI)


def yaw_mode_from_keys(
    yaw_mode: str, yaw_deg: float, yaw_target_m: Sequence[float] | None
) -> YawMode:
    """The mode named by the profile keys ``yaw_mode``, ``yaw_deg``, ``yaw_target_m``.

    ``yaw_deg`` is the heading of "fixed" and the fallback heading of the other two.
    """
    if yaw_mode == "fixed":
        if yaw_target_m is not None:
            raise ValueError("yaw_target_m is only used with yaw_mode = 'point'")
        return FixedYaw(yaw_deg)
    if yaw_mode == "velocity":
        if yaw_target_m is not None:
            raise ValueError("yaw_target_m is only used with yaw_mode = 'point'")
        return AlongVelocity(fallback_yaw_deg=yaw_deg)
    if yaw_mode == "point":
        if yaw_target_m is None:
            raise ValueError("yaw_target_m is required with yaw_mode = 'point'")
        return PointAt(vec3(yaw_target_m, "yaw_target_m"), fallback_yaw_deg=yaw_deg)
    raise ValueError(f"yaw_mode = {yaw_mode!r} is not one of 'fixed', 'velocity', 'point'")


YAW_MODES = ("fixed", "velocity", "point")
"""Allowed values of the profile key ``yaw_mode``."""
