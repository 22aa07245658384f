"""Minimum-snap piecewise polynomials through waypoints, with limit-aware time allocation.

Per axis, segment ``i`` (duration ``T_i``) is a degree-7 polynomial in the normalized
time ``u = (t - t_i) / T_i``: ``p_i(u) = sum_k c_ik u^k``. The coefficients minimize the
integrated squared snap (Mellinger and Kumar 2011, eq. 10; Richter, Bry and Roy 2016,
sec. 3) ::

    J = sum_i int_0^{T_i} |d^4 p_i / dt^4|^2 dt = sum_i T_i^-7 c_i^T Q c_i,
    Q_jk = j!/(j-4)! k!/(k-4)! / (j + k - 7)   (j, k >= 4, else 0)

subject to the equality constraints ``A c = b``: rest at both ends (velocity,
acceleration and jerk zero), every waypoint as a position constraint on both sides of
its knot, and velocity, acceleration and jerk continuous at interior knots. Their values
there are free and the optimizer chooses them. The QP ``min c^T Q c, A c = b`` is solved
once, at construction, through its KKT system ``[[2Q, A^T], [A, 0]] [c; l] = [0; b]``
(numpy; nonsingular because a path with zero snap that meets homogeneous constraints is
zero). The optimum is a degree-7 spline with snap, crackle and pop continuous as well
(the Euler-Lagrange conditions of the free knot derivatives), so the reference is C6.
The tests check this.

Time allocation (``build_waypoint_trajectory``): segment times start at
``distance / speed`` of each segment, then all of them are stretched by one factor
``alpha >= 1``, repeated until the densely sampled peaks respect the limits. Stretching
all times by ``alpha`` maps the min-snap solution onto itself, ``p(t) -> p(t / alpha)``,
so speed scales by ``1/alpha``, acceleration by ``1/alpha^2`` and jerk by ``1/alpha^3``;
tilt ``atan2(|a_h|, g - a_d)`` shrinks monotonically with ``1/alpha^2`` and is solved for
by bisection. Times are never shortened: the per-segment speeds are what the plan asked.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np

from offboard.trajectory.base import Trajectory, vec3
from offboard.trajectory.feasibility import G_M_S2, Limits
from offboard.trajectory.yaw import YawMode, with_yaw
from offboard.types import Reference, Vec3

_DEGREE = 7
_N_COEFFS = _DEGREE + 1
_REST_ORDER = 3  # velocity, acceleration, jerk zero at both ends; continuous at knots
_PEAK_SAMPLES_PER_SEGMENT = 400  # dense grid for the time allocation's peak search
_MAX_ALLOCATION_ROUNDS = 20
_MARGIN = 1.001  # stretch 0.1 % beyond the sampled need, for peaks between samples
_MIN_SEGMENT_M = 1e-6  # consecutive waypoints closer than this are duplicates


def _falling(n: int, k: int) -> float:
    """n (n-1) ... (n-k+1): the factor of u^(n-k) in the k-th derivative of u^n."""
    out = 1.0
    for i in range(k):
        out *= n - i
    return out


def _snap_cost() -> np.ndarray:
    q = np.zeros((_N_COEFFS, _N_COEFFS))
    for j in range(4, _N_COEFFS):
        for k in range(4, _N_COEFFS):
            q[j, k] = _falling(j, 4) * _falling(k, 4) / (j + k - 7)
    return q


def _derivative_row(order: int, u: float) -> np.ndarray:
    """d^order/du^order of (1, u, ..., u^7) at u."""
    row = np.zeros(_N_COEFFS)
    for n in range(order, _N_COEFFS):
        row[n] = _falling(n, order) * u ** (n - order)
    return row


def min_snap_qp(
    waypoints_m: np.ndarray, durations_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The QP ``min c^T H c subject to A c = b`` of the module docstring: ``(H, A, b)``.

    ``c`` stacks the normalized coefficients of each segment (8 per segment); ``b`` has
    one column per axis. Time is measured in units of the mean segment time, which keeps
    cost and constraint rows near 1 without changing the optimum: derivative rows carry
    ``(T_ref / T_i)^order`` and the cost ``(T_ref / T_i)^7``.
    """
    m = len(durations_s)
    n = _N_COEFFS * m
    scale = float(np.mean(durations_s)) / durations_s
    q = _snap_cost()
    cost = np.zeros((n, n))
    for i in range(m):
        block = slice(_N_COEFFS * i, _N_COEFFS * (i + 1))
        cost[block, block] = q * scale[i] ** 7
    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []

    def constraint(entries: list[tuple[int, np.ndarray]], value: Sequence[float]) -> None:
        row = np.zeros(n)
        for segment, coefficients in entries:
            row[_N_COEFFS * segment : _N_COEFFS * (segment + 1)] += coefficients
        rows.append(row)
        rhs.append(np.asarray(value, dtype=float))

    zero = np.zeros(3)
    constraint([(0, _derivative_row(0, 0.0))], waypoints_m[0])
    constraint([(m - 1, _derivative_row(0, 1.0))], waypoints_m[m])
    for order in range(1, _REST_ORDER + 1):
        constraint([(0, _derivative_row(order, 0.0) * scale[0] ** order)], zero)
        constraint([(m - 1, _derivative_row(order, 1.0) * scale[m - 1] ** order)], zero)
    for knot in range(1, m):
        before, after = knot - 1, knot
        constraint([(before, _derivative_row(0, 1.0))], waypoints_m[knot])
        constraint([(after, _derivative_row(0, 0.0))], waypoints_m[knot])
        for order in range(1, _REST_ORDER + 1):
            constraint(
                [
                    (before, _derivative_row(order, 1.0) * scale[before] ** order),
                    (after, -_derivative_row(order, 0.0) * scale[after] ** order),
                ],
                zero,
            )
    return cost, np.array(rows), np.array(rhs)


def min_snap_coefficients(waypoints_m: np.ndarray, durations_s: np.ndarray) -> np.ndarray:
    """Normalized-time coefficients ``c[i, axis, k]`` of the min-snap path.

    ``waypoints_m`` has shape (M + 1, 3), ``durations_s`` shape (M,). Solves the KKT
    system of ``min_snap_qp`` for all three axes at once.
    """
    cost, a, b = min_snap_qp(np.asarray(waypoints_m, float), np.asarray(durations_s, float))
    n, k = len(cost), len(a)
    kkt = np.zeros((n + k, n + k))
    kkt[:n, :n] = 2.0 * cost
    kkt[:n, n:] = a.T
    kkt[n:, :n] = a
    solution = np.linalg.solve(kkt, np.vstack([np.zeros((n, 3)), b]))
    m = len(durations_s)
    return solution[:n].reshape(m, _N_COEFFS, 3).transpose(0, 2, 1).copy()


class PiecewisePolynomial(Trajectory):
    """A degree-7 piecewise polynomial reference (e.g. a min-snap path), yaw fixed.

    Args:
        coefficients: ``c[i][axis][k]``, the coefficient of ``u^k`` of segment ``i`` on
            axis ``axis`` (N, E, D) in the normalized time ``u = (t - t_i) / T_i``.
        durations_s: segment durations ``T_i`` [s], each > 0.
        yaw_rad: heading [rad] throughout.
    """

    def __init__(
        self,
        coefficients: Sequence[Sequence[Sequence[float]]] | np.ndarray,
        durations_s: Sequence[float] | np.ndarray,
        yaw_rad: float = 0.0,
    ) -> None:
        c = np.asarray(coefficients, dtype=float)
        durations = np.asarray(durations_s, dtype=float)
        if c.ndim != 3 or c.shape[1:] != (3, _N_COEFFS) or len(c) != len(durations):
            raise ValueError(
                f"coefficients of shape {c.shape} must be (segments, 3, {_N_COEFFS}) with "
                f"one segment per duration ({len(durations)})"
            )
        if not (np.all(np.isfinite(durations)) and np.all(durations > 0.0)):
            raise ValueError(f"durations_s = {durations.tolist()} must all be > 0")
        self.coefficients = c
        self.durations_s = tuple(float(d) for d in durations)
        self.knots_s = tuple(float(t) for t in np.concatenate([[0.0], np.cumsum(durations)]))
        self.duration_s = self.knots_s[-1]
        self.yaw_rad = float(yaw_rad)
        self._starts = list(self.knots_s[:-1])
        # Per segment: (start, 1/T, then per axis the 8 + 7 + 6 + 5 + 4 coefficients of
        # position .. snap in u, already divided by T^order): plain floats for sample().
        segments = []
        for i, duration in enumerate(self.durations_s):
            axes = []
            for axis in range(3):
                flat = []
                for order in range(5):
                    for power in range(_N_COEFFS - order):
                        factor = _falling(power + order, order) / duration**order
                        flat.append(float(c[i, axis, power + order]) * factor)
                axes.append(tuple(flat))
            segments.append((self.knots_s[i], 1.0 / duration, *axes))
        self._segments = segments

    def _evaluate(self, t_s: float, tau_s: float) -> Reference:
        return Reference(t_s, *self._parts(tau_s), self.yaw_rad, 0.0, 0.0)

    def _parts(self, tau_s: float) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3]:
        """Position .. snap at ``tau_s`` (see ``yaw.Parts``)."""
        i = bisect.bisect_right(self._starts, tau_s) - 1
        start, inv_t, cn, ce, cd = self._segments[i if i > 0 else 0]
        u = (tau_s - start) * inv_t
        pn, vn, an, jn, sn = _horner(cn, u)
        pe, ve, ae, je, se = _horner(ce, u)
        pd, vd, ad, jd, sd = _horner(cd, u)
        return (pn, pe, pd), (vn, ve, vd), (an, ae, ad), (jn, je, jd), (sn, se, sd)

    def sampled(self, samples_per_segment: int) -> tuple[np.ndarray, ...]:
        """Velocity, acceleration and jerk on a dense grid, shape (n, 3) each (numpy)."""
        u = np.linspace(0.0, 1.0, samples_per_segment)
        powers = np.vander(u, _N_COEFFS, increasing=True)  # (n, 8): u^0 .. u^7
        out = []
        for order in (1, 2, 3):
            matrix = np.zeros((_N_COEFFS, _N_COEFFS))  # maps coefficients to the derivative
            for power in range(_N_COEFFS - order):
                matrix[power + order, power] = _falling(power + order, order)
            parts = [
                powers @ (self.coefficients[i] @ matrix).T / duration**order
                for i, duration in enumerate(self.durations_s)
            ]
            out.append(np.vstack(parts))
        return tuple(out)

    def __repr__(self) -> str:
        return (
            f"PiecewisePolynomial(segments={len(self.durations_s)}, "
            f"duration_s={self.duration_s:.3f})"
        )


def _horner(c: tuple[float, ...], u: float) -> tuple[float, float, float, float, float]:
    (p0, p1, p2, p3, p4, p5, p6, p7, v0, v1, v2, v3, v4, v5, v6,
     a0, a1, a2, a3, a4, a5, j0, j1, j2, j3, j4, s0, s1, s2, s3) = c  # fmt: skip
    return (
        p0 + u * (p1 + u * (p2 + u * (p3 + u * (p4 + u * (p5 + u * (p6 + u * p7)))))),
        v0 + u * (v1 + u * (v2 + u * (v3 + u * (v4 + u * (v5 + u * v6))))),
        a0 + u * (a1 + u * (a2 + u * (a3 + u * (a4 + u * a5)))),
        j0 + u * (j1 + u * (j2 + u * (j3 + u * j4))),
        s0 + u * (s1 + u * (s2 + u * s3)),
    )


def _stretch_needed(trajectory: PiecewisePolynomial, limits: Limits) -> float:
    """The time stretch factor (>= 1) that brings the sampled peaks within ``limits``."""
    vel, acc, jerk = trajectory.sampled(_PEAK_SAMPLES_PER_SEGMENT)
    speed = float(np.max(np.linalg.norm(vel, axis=1)))
    accel = float(np.max(np.linalg.norm(acc, axis=1)))
    alpha = max(1.0, speed / limits.max_speed_m_s, math.sqrt(accel / limits.max_accel_m_s2))
    if limits.max_jerk_m_s3 is not None:
        peak_jerk = float(np.max(np.linalg.norm(jerk, axis=1)))
        alpha = max(alpha, (peak_jerk / limits.max_jerk_m_s3) ** (1.0 / 3.0))
    horizontal = np.hypot(acc[:, 0], acc[:, 1])
    max_tilt = math.radians(limits.max_tilt_deg)

    def tilt_ok(stretch: float) -> bool:
        s = 1.0 / (stretch * stretch)
        return bool(np.all(np.arctan2(s * horizontal, G_M_S2 - s * acc[:, 2]) <= max_tilt))

    if not tilt_ok(alpha):
        lo, hi = alpha, 2.0 * alpha
        while not tilt_ok(hi):
            lo, hi = hi, 2.0 * hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if tilt_ok(mid) else (mid, hi)
        alpha = hi
    return alpha


def build_waypoint_trajectory(
    waypoints_m: Sequence[Vec3],
    speeds_m_s: float | Sequence[float],
    limits: Limits,
    yaw: YawMode | None = None,
) -> Trajectory:
    """A min-snap path from rest at the first waypoint to rest at the last, through all.

    Args:
        waypoints_m: NED points [m], at least 2, no two consecutive ones equal.
        speeds_m_s: mean speed [m/s] of each segment (one number for all, or one per
            segment, e.g. from MAV_CMD_DO_CHANGE_SPEED); sets the initial segment times
            ``distance / speed`` before the limits stretch them.
        limits: peak speed, acceleration, tilt (and optionally jerk) the path respects.
        yaw: heading mode (``offboard.trajectory.yaw``); None: fixed north.

    Returns a ``PiecewisePolynomial`` (or its yaw wrapper) that passes through every
    waypoint, is C6, at rest (velocity, acceleration, jerk zero) at both ends, and whose
    sampled peaks respect ``limits``. Raises ValueError naming the bad argument.
    """
    points = [vec3(p, f"waypoints_m[{i}]") for i, p in enumerate(waypoints_m)]
    if len(points) < 2:
        raise ValueError(f"waypoints_m has {len(points)} point(s); need at least 2")
    pts = np.array(points)
    distances = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    for i, distance in enumerate(distances):
        if distance < _MIN_SEGMENT_M:
            raise ValueError(
                f"waypoints_m[{i + 1}] = {list(points[i + 1])} duplicates waypoints_m[{i}]"
            )
    segments = len(distances)
    if isinstance(speeds_m_s, int | float):
        speeds = [float(speeds_m_s)] * segments
    else:
        speeds = [float(s) for s in speeds_m_s]
        if len(speeds) != segments:
            raise ValueError(
                f"speeds_m_s has {len(speeds)} entries; need one per segment ({segments})"
            )
    for i, speed in enumerate(speeds):
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speeds_m_s[{i}] = {speed:g} m/s must be > 0")
    durations = distances / np.array(speeds)
    for _ in range(_MAX_ALLOCATION_ROUNDS):
        path = PiecewisePolynomial(min_snap_coefficients(pts, durations), durations)
        alpha = _stretch_needed(path, limits)
        if alpha <= 1.0:
            break
        durations = durations * alpha * _MARGIN
    else:  # pragma: no cover - the scaling laws are exact, one round suffices
        raise ValueError("waypoints_m: time allocation did not converge")
    return path if yaw is None else with_yaw(path, yaw)
