"""Trajectory generators: min-snap waypoints, figure-eight, helix, polyline, yaw modes,
feasibility, and their profile keys."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.config.profile import load_profile
from offboard.config.schema import ConfigError
from offboard.trajectory import (
    AlongVelocity,
    Circle,
    Figure8,
    FixedYaw,
    Helix,
    Limits,
    PiecewisePolynomial,
    PointAt,
    Polyline,
    Trajectory,
    build_trajectory,
    build_waypoint_trajectory,
    check_feasibility,
    min_snap_coefficients,
    tilt_rad,
    with_yaw,
)
from offboard.trajectory.feasibility import G_M_S2
from offboard.trajectory.polynomial import min_snap_qp
from offboard.types import Reference

PROFILES = Path(__file__).resolve().parents[1] / "mission_profiles"
FIELDS = ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "snap_m_s4")
SQUARE = [(0.0, 0.0, -10.0), (10.0, 0.0, -10.0), (10.0, 10.0, -12.0), (0.0, 10.0, -10.0)]
NO_LIMITS = Limits(max_speed_m_s=1e6, max_accel_m_s2=1e6, max_tilt_deg=89.9)


def norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


def diff(a, b) -> float:
    return norm([x - y for x, y in zip(a, b, strict=True)])


def central(traj: Trajectory, t: float, field: str, h: float):
    lo, hi = getattr(traj.sample(t - h), field), getattr(traj.sample(t + h), field)
    return tuple((b - a) / (2.0 * h) for a, b in zip(lo, hi, strict=True))


def assert_derivatives_consistent(traj: Trajectory, t: float, h: float, rel: float) -> None:
    """Each of velocity .. snap is the central difference of the one before."""
    for lower, upper in zip(FIELDS, FIELDS[1:], strict=False):
        numeric = central(traj, t, lower, h)
        exact = getattr(traj.sample(t), upper)
        assert diff(numeric, exact) <= rel * (1.0 + norm(exact)), (t, upper, numeric, exact)


def peaks(traj: Trajectory, dt: float = 0.002) -> tuple[float, float, float]:
    """Sampled peak speed, acceleration and tilt [rad]."""
    speed = accel = tilt = 0.0
    for i in range(int(traj.duration_s / dt) + 1):
        r = traj.sample(i * dt)
        speed = max(speed, norm(r.velocity_m_s))
        accel = max(accel, norm(r.acceleration_m_s2))
        tilt = max(tilt, tilt_rad(r.acceleration_m_s2))
    return speed, accel, tilt


# --- minimum snap ------------------------------------------------------------------------


def test_min_snap_passes_through_every_waypoint_and_rests_at_the_ends():
    # GIVEN a 3-segment square at 5 m/s mean and generous limits
    traj = build_waypoint_trajectory(SQUARE, 5.0, NO_LIMITS)
    assert isinstance(traj, PiecewisePolynomial)
    # THEN segment times are distance / speed: 10/5 = 2 s, then sqrt(10^2 + 2^2)/5 = 2.04 s twice
    assert traj.durations_s == pytest.approx((2.0, math.sqrt(104.0) / 5.0, math.sqrt(104.0) / 5.0))
    # AND the knots are the waypoints, exactly
    for knot, waypoint in zip(traj.knots_s, SQUARE, strict=True):
        assert traj.sample(knot).position_m == pytest.approx(waypoint, abs=1e-9)
    # AND velocity, acceleration and jerk are zero at both ends
    for t in (0.0, traj.duration_s):
        r = traj.sample(t)
        for field in FIELDS[1:4]:
            assert norm(getattr(r, field)) < 1e-9, (t, field)
    # AND past the end it holds the last waypoint
    assert traj.sample(traj.duration_s + 5.0).position_m == pytest.approx(SQUARE[-1])


def test_min_snap_of_two_points_is_the_order7_smoothstep():
    # GIVEN 2 waypoints 20 m apart at 10 m/s: T = 2 s. Rest to jerk at both ends and
    # degree 7 leave one polynomial, the smoothstep: p = 20 s(t / 2).
    traj = build_waypoint_trajectory([(0, 0, 0), (20, 0, 0)], 10.0, NO_LIMITS)
    # THEN at mid-time: position 10 m, speed s'(1/2) 20 / 2 = 2.1875 * 10 = 21.875 m/s
    mid = traj.sample(1.0)
    assert mid.position_m == pytest.approx((10.0, 0.0, 0.0), abs=1e-9)
    assert mid.velocity_m_s == pytest.approx((21.875, 0.0, 0.0), abs=1e-9)


def test_min_snap_is_continuous_to_crackle_across_knots():
    # GIVEN an uneven 5-segment path (segment times 1 .. 5 s)
    points = [(0, 0, 0), (5, 0, 0), (5, 12, -3), (-8, 12, -1), (-8, -10, -6), (0, 0, 0)]
    traj = build_waypoint_trajectory(points, 5.0, NO_LIMITS)
    eps, h = 1e-9, 1e-4
    for knot in traj.knots_s[1:-1]:
        before, after = traj.sample(knot - eps), traj.sample(knot + eps)
        # THEN position .. snap agree on both sides (snap only because it is optimal:
        # the constraints tie position .. jerk, the optimizer frees the rest)
        for field in FIELDS:
            a, b = getattr(before, field), getattr(after, field)
            assert diff(a, b) <= 1e-6 * (1.0 + norm(a)), (knot, field, a, b)
        # AND so does crackle: one-sided differences of snap match
        left = [(x - y) / h for x, y in zip(before.snap_m_s4, traj.sample(knot - h).snap_m_s4,
                                            strict=True)]
        right = [(y - x) / h for x, y in zip(after.snap_m_s4, traj.sample(knot + h).snap_m_s4,
                                             strict=True)]
        assert diff(left, right) <= 1e-3 * (1.0 + norm(left)), (knot, left, right)


def test_min_snap_beats_every_other_path_meeting_the_constraints():
    # GIVEN the QP (H, A, b) of the square and its solution c*
    points = np.array(SQUARE)
    traj = build_waypoint_trajectory(SQUARE, 5.0, NO_LIMITS)
    durations = np.array(traj.durations_s)
    cost, a, b = min_snap_qp(points, durations)
    optimum = min_snap_coefficients(points, durations)  # (segment, axis, k)
    c = optimum.transpose(0, 2, 1).reshape(-1, 3)  # stacked like the QP, one column per axis
    # THEN c* meets A c = b: waypoints, rest at both ends, continuity to jerk
    assert np.allclose(a @ c, b, atol=1e-9)
    # AND every direction n that keeps the constraints (A n = 0) raises the cost:
    # J(c* + n) - J(c*) = n^T H n > 0 with a zero first-order term (stationarity)
    null = np.linalg.svd(a)[2][len(a):].T
    # 24 coefficients - 18 constraints = 6 free: velocity, accel, jerk at 2 interior knots
    assert null.shape[1] == 8 * 3 - len(a) == 6
    rng = np.random.default_rng(5)
    for _ in range(10):
        n = null @ rng.normal(size=null.shape[1])
        for axis in range(3):
            first_order = 2.0 * c[:, axis] @ cost @ n
            assert abs(first_order) < 1e-8 * (1.0 + abs(n @ cost @ n))
        assert n @ cost @ n > 0.0


waypoint_sets = st.lists(
    st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-30, 0)),
    min_size=2,
    max_size=6,
).filter(lambda pts: all(math.dist(a, b) > 1.0 for a, b in zip(pts, pts[1:], strict=False)))


@settings(max_examples=25, deadline=None)
@given(waypoint_sets, st.floats(1.0, 12.0), st.floats(0.01, 0.99))
def test_min_snap_derivatives_match_finite_differences(points, speed, fraction):
    # GIVEN random waypoints and the default limits; WHEN differentiated numerically
    traj = build_waypoint_trajectory(points, speed, Limits())
    t = fraction * traj.duration_s
    # THEN velocity .. snap are the derivatives of position .. jerk
    assert_derivatives_consistent(traj, t, h=1e-5, rel=1e-4)
    # AND the path goes through every waypoint
    for knot, waypoint in zip(traj.knots_s, points, strict=True):
        assert diff(traj.sample(knot).position_m, waypoint) < 1e-6


def test_time_allocation_stretches_to_the_speed_limit():
    # GIVEN 100 m at a requested 50 m/s (T = 2 s, peak 2.1875 * 100 / 2 = 109 m/s) and
    # max 15 m/s: T must become 2.1875 * 100 / 15 = 14.58 s
    limits = Limits(max_speed_m_s=15.0, max_accel_m_s2=1e3, max_tilt_deg=89.0)
    traj = build_waypoint_trajectory([(0, 0, 0), (100, 0, 0)], 50.0, limits)
    assert traj.duration_s == pytest.approx(2.1875 * 100.0 / 15.0, rel=2e-3)
    speed, _, _ = peaks(traj)
    # THEN the peak is at the limit, not above, and within 0.2 % of it
    assert 0.998 * 15.0 <= speed <= 15.0
    assert check_feasibility(traj, limits) == []


def test_time_allocation_stretches_to_the_acceleration_limit():
    # GIVEN 10 m straight down (tilt 0) with max 2 m/s^2: peak |s''| D / T^2 = 7.5132 * 10 / T^2,
    # so T = sqrt(7.5132 * 10 / 2) = 6.13 s
    limits = Limits(max_speed_m_s=100.0, max_accel_m_s2=2.0, max_tilt_deg=89.0)
    traj = build_waypoint_trajectory([(0, 0, -10), (0, 0, 0)], 20.0, limits)
    assert traj.duration_s == pytest.approx(math.sqrt(7.5132 * 10.0 / 2.0), rel=2e-3)
    _, accel, _ = peaks(traj)
    assert 0.995 * 2.0 <= accel <= 2.0


def test_time_allocation_stretches_to_the_tilt_limit():
    # GIVEN a level 10 m hop with max tilt 10 deg: level acceleration <= g tan 10 deg
    # = 1.729 m/s^2, so T = sqrt(7.5132 * 10 / 1.729) = 6.59 s
    limits = Limits(max_speed_m_s=100.0, max_accel_m_s2=100.0, max_tilt_deg=10.0)
    traj = build_waypoint_trajectory([(0, 0, -5), (10, 0, -5)], 20.0, limits)
    level = G_M_S2 * math.tan(math.radians(10.0))
    assert traj.duration_s == pytest.approx(math.sqrt(7.5132 * 10.0 / level), rel=2e-3)
    _, _, tilt = peaks(traj)
    assert math.radians(9.95) <= tilt <= math.radians(10.0)
    assert check_feasibility(traj, limits) == []


@settings(max_examples=15, deadline=None)
@given(waypoint_sets, st.floats(2.0, 30.0))
def test_time_allocation_respects_all_three_limits(points, speed):
    # GIVEN any plan and tight limits; THEN the feasibility check finds nothing
    limits = Limits(max_speed_m_s=8.0, max_accel_m_s2=6.0, max_tilt_deg=25.0)
    traj = build_waypoint_trajectory(points, speed, limits)
    assert check_feasibility(traj, limits, dt_s=0.005) == []


def test_time_allocation_never_shortens_the_requested_times():
    # GIVEN a slow plan, well inside the limits; THEN the times stay distance / speed
    traj = build_waypoint_trajectory(SQUARE, 1.0, Limits())
    assert traj.durations_s[0] == pytest.approx(10.0)


def test_per_segment_speeds_set_the_initial_times():
    # GIVEN speeds 5 and 2 m/s over 10 m and 10.2 m legs: 2 s and 5.1 s
    traj = build_waypoint_trajectory(SQUARE[:3], [5.0, 2.0], NO_LIMITS)
    assert traj.durations_s == pytest.approx((2.0, math.sqrt(104.0) / 2.0))


@pytest.mark.parametrize(
    ("points", "speeds", "message"),
    [
        ([(0, 0, 0)], 5.0, "waypoints_m has 1 point(s); need at least 2"),
        ([], 5.0, "waypoints_m has 0 point(s); need at least 2"),
        ([(0, 0, 0), (1, 0, 0), (1, 0, 0)], 5.0,
         "waypoints_m[2] = [1.0, 0.0, 0.0] duplicates waypoints_m[1]"),
        ([(0, 0, 0), (1, 0, 0)], [5.0, 5.0], "speeds_m_s has 2 entries; need one per segment (1)"),
        ([(0, 0, 0), (1, 0, 0)], [0.0], "speeds_m_s[0] = 0 m/s must be > 0"),
        ([(0, 0, 0), (1, 0)], 5.0, "waypoints_m[1] = (1, 0) must be 3 numbers"),
    ],
)
def test_waypoint_errors_name_the_problem(points, speeds, message):
    with pytest.raises(ValueError) as info:
        build_waypoint_trajectory(points, speeds, Limits())
    assert str(info.value) == message


def test_waypoint_trajectory_takes_a_yaw_mode():
    # GIVEN the square with yaw along velocity; THEN at each knot yaw is the heading
    traj = build_waypoint_trajectory(SQUARE, 5.0, Limits(), yaw=AlongVelocity())
    assert isinstance(traj.inner, PiecewisePolynomial)
    for knot in traj.inner.knots_s[1:-1]:
        r = traj.sample(knot)
        heading = math.atan2(r.velocity_m_s[1], r.velocity_m_s[0])
        assert math.remainder(r.yaw_rad - heading, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


# --- figure eight and helix -----------------------------------------------------------------


FIGURE8 = dict(center_m=(1.0, 2.0, -20.0), half_length_m=12.0, half_width_m=6.0,
               speed_m_s=10.0, ramp_s=4.0, cruise_s=20.0)


def test_figure8_closed_form_values():
    fig = Figure8(**FIGURE8)
    # GIVEN a = 12, b = 6: phase rate 10 / sqrt(144 + 144) = 0.58926 rad/s at cruise
    assert fig.rate_rad_s == pytest.approx(10.0 / math.sqrt(288.0))
    # THEN it starts at rest on the crossing point
    start = fig.sample(0.0)
    assert start.position_m == pytest.approx(FIGURE8["center_m"])
    assert norm(start.velocity_m_s) == 0.0
    # AND at cruise, at the crossing (theta = 2 pi: the first full loop), the speed is
    # the peak 10 m/s and the velocity is w (a, 2b) = (7.07, 7.07)
    theta_ramp = 0.5 * fig.rate_rad_s * 4.0
    t_cross = 1.0 + 4.0 + (2.0 * math.pi - theta_ramp) / fig.rate_rad_s
    r = fig.sample(t_cross)
    assert r.position_m == pytest.approx(FIGURE8["center_m"], abs=1e-9)
    assert r.velocity_m_s == pytest.approx((7.0711, 7.0711, 0.0), abs=1e-3)
    # AND at a lobe tip (theta = 2 pi + pi/2) the acceleration is -a w^2 north = -4.17 m/s^2
    tip = fig.sample(t_cross + 0.5 * math.pi / fig.rate_rad_s)
    assert tip.position_m == pytest.approx((13.0, 2.0, -20.0), abs=1e-9)
    assert tip.acceleration_m_s2 == pytest.approx((-12.0 * fig.rate_rad_s**2, 0.0, 0.0),
                                                  abs=1e-9)
    speed, _, _ = peaks(fig)
    assert speed == pytest.approx(10.0, abs=1e-3)


@given(st.floats(0.0, 1.0), st.floats(-180.0, 180.0))
@settings(deadline=None)
def test_figure8_derivatives_match_finite_differences(fraction, axis_deg):
    fig = Figure8(**FIGURE8, axis_deg=axis_deg)
    assert_derivatives_consistent(fig, fraction * fig.duration_s, h=1e-5, rel=1e-4)


def test_helix_closed_form_values():
    # GIVEN R = 8 m, 3-D speed 5 m/s, climb 3 m/s: horizontal 4 m/s, rate 0.5 rad/s
    helix = Helix((0.0, 0.0, -10.0), 8.0, 5.0, 3.0, ramp_s=2.0, cruise_s=10.0)
    assert helix.rate_rad_s == pytest.approx(0.5)
    # THEN at cruise: velocity (.., .., -3), speed 5, centripetal 4^2 / 8 = 2 m/s^2
    r = helix.sample(6.0)
    assert r.velocity_m_s[2] == pytest.approx(-3.0)
    assert norm(r.velocity_m_s) == pytest.approx(5.0)
    assert norm(r.acceleration_m_s2) == pytest.approx(2.0)
    assert math.hypot(r.position_m[0], r.position_m[1]) == pytest.approx(8.0)
    # AND the climb is 3 m/s over cruise + one ramp: 3 * 12 = 36 m
    assert helix.climb_m == pytest.approx(36.0)
    assert helix.end_position_m[2] == pytest.approx(-46.0)


@given(st.floats(0.0, 1.0), st.booleans(), st.floats(-5.0, 5.0))
@settings(deadline=None)
def test_helix_derivatives_match_finite_differences(fraction, clockwise, climb):
    helix = Helix((3.0, -2.0, -10.0), 6.0, 7.0, climb, 3.0, 5.0, 0.4, clockwise=clockwise)
    assert_derivatives_consistent(helix, fraction * helix.duration_s, h=1e-5, rel=1e-4)


def test_helix_without_climb_is_the_circle():
    # GIVEN the same circle as a Circle and as a Helix with climb 0
    args = dict(center_m=(0.0, 0.0, -20.0), radius_m=10.2, speed_m_s=14.3, ramp_s=5.0,
                cruise_s=12.0, start_angle_rad=0.3, clockwise=True)
    helix, circle = Helix(**{**args, "climb_m_s": 0.0}), Circle(**args)
    for t in (0.5, 3.0, 9.0, 20.0, 23.5):
        for field in FIELDS:
            assert diff(getattr(helix.sample(t), field), getattr(circle.sample(t), field)) < 1e-9


def test_helix_rejects_climb_faster_than_speed():
    with pytest.raises(ValueError, match="climb_m_s = 5 m/s must be smaller"):
        Helix((0, 0, 0), 5.0, 4.0, 5.0, 1.0, 1.0)


# --- polyline --------------------------------------------------------------------------------


L_SHAPE = [(0.0, 0.0, -10.0), (20.0, 0.0, -10.0), (20.0, 20.0, -10.0)]


def test_polyline_flies_the_legs_and_rounds_the_corner_without_stopping():
    # GIVEN an L (90 deg turn) at 5 m/s with 5 m/s^2 corners: |dv| = 5 sqrt 2 = 7.07 m/s,
    # blend 2.1875 * 7.07 / 5 = 3.09 s, corner cut 0.0684 * 7.07 * 3.09 = 1.50 m
    line = Polyline(L_SHAPE, 5.0, ramp_s=2.0, corner_accel_m_s2=5.0)
    assert line.corner_widths_s == pytest.approx((2.1875 * 5.0 * math.sqrt(2) / 5.0,))
    assert line.corner_cut_m(1) == pytest.approx(1.4954, abs=1e-4)
    # THEN it starts and ends at rest on the end vertices
    assert line.sample(0.0).position_m == L_SHAPE[0]
    end = line.sample(line.duration_s)
    assert end.position_m == pytest.approx(L_SHAPE[-1])
    assert norm(end.velocity_m_s) == pytest.approx(0.0, abs=1e-12)
    # AND mid-leg it is on the leg at 5 m/s: t = 1 + 1 (half ramp) + 10 / 5 = 4 s is at (10, 0)
    mid = line.sample(4.0)
    assert mid.position_m == pytest.approx((10.0, 0.0, -10.0))
    assert mid.velocity_m_s == pytest.approx((5.0, 0.0, 0.0))
    # AND the speed through the corner never drops below 5 cos 45 deg = 3.54 m/s,
    # and the acceleration never exceeds 5 m/s^2
    # (the blend spans t_corner -+ 1.55 s; the start ramp, 5 * 2.1875 / 2 = 5.47 m/s^2
    # peak, is set by ramp_s instead)
    t_corner = 1.0 + 1.0 + 4.0
    corner = [line.sample(t_corner + dt) for dt in np.linspace(-2, 2, 401)]
    slowest = min(norm(r.velocity_m_s) for r in corner)
    assert slowest == pytest.approx(5.0 * math.cos(math.pi / 4), abs=1e-3)
    assert max(norm(r.acceleration_m_s2) for r in corner) == pytest.approx(5.0, abs=1e-3)
    # AND at mid-corner it passes 1.50 m inside the vertex
    assert diff(line.sample(t_corner).position_m, L_SHAPE[1]) == pytest.approx(1.4954, abs=1e-4)


@given(st.floats(0.0, 1.0))
@settings(deadline=None)
def test_polyline_derivatives_match_finite_differences(fraction):
    line = Polyline(L_SHAPE + [(0.0, 25.0, -14.0)], 5.0, ramp_s=2.0, corner_accel_m_s2=6.0)
    assert_derivatives_consistent(line, fraction * line.duration_s, h=1e-5, rel=1e-4)


def test_polyline_rejects_short_legs_and_reversals():
    # 20 m legs at 20 m/s with 2 m/s^2 corners need blends of 2.1875 * 28.3 / 2 = 31 s
    with pytest.raises(ValueError, match=r"waypoints_m\[0\] \.\. \[1\]: leg of 20.00 m is shorter"):
        Polyline(L_SHAPE, 20.0, ramp_s=2.0, corner_accel_m_s2=2.0)
    with pytest.raises(ValueError, match=r"waypoints_m\[1\] turns by 180.0 deg"):
        Polyline([(0, 0, 0), (20, 0, 0), (0, 0, 0)], 2.0, ramp_s=1.0, corner_accel_m_s2=5.0)


# --- yaw modes --------------------------------------------------------------------------------


def test_velocity_yaw_is_the_heading_of_the_velocity():
    # GIVEN a figure-eight with yaw along velocity
    traj = with_yaw(Figure8(**FIGURE8), AlongVelocity(min_speed_m_s=0.5))
    for t in np.linspace(2.0, 18.0, 41):
        r = traj.sample(float(t))
        heading = math.atan2(r.velocity_m_s[1], r.velocity_m_s[0])
        # THEN yaw is the heading modulo 2 pi
        assert math.remainder(r.yaw_rad - heading, 2.0 * math.pi) == pytest.approx(0.0, abs=1e-9)


@given(st.floats(2.0, 30.0))
@settings(deadline=None, max_examples=30)
def test_yaw_rate_and_accel_are_derivatives_of_yaw(t):
    traj = with_yaw(Figure8(**FIGURE8), AlongVelocity(min_speed_m_s=0.5))
    h = 1e-5
    lo, mid, hi = traj.sample(t - h), traj.sample(t), traj.sample(t + h)
    assert (hi.yaw_rad - lo.yaw_rad) / (2 * h) == pytest.approx(mid.yaw_rate_rad_s, abs=1e-4)
    assert (hi.yaw_rate_rad_s - lo.yaw_rate_rad_s) / (2 * h) == pytest.approx(
        mid.yaw_accel_rad_s2, abs=1e-3
    )


def test_velocity_yaw_unwraps_across_pi():
    # GIVEN a clockwise circle (R = 5 m, 5 m/s) over 4 laps: the heading winds 8 pi
    circle = Circle((0.0, 0.0, -10.0), 5.0, 5.0, ramp_s=2.0, cruise_s=4 * 2 * math.pi,
                    clockwise=True)
    traj = with_yaw(circle, AlongVelocity())
    yaws = [traj.sample(float(t)).yaw_rad for t in np.arange(0.0, traj.duration_s, 0.004)]
    # THEN no step jumps (at 1 rad/s a 4 ms step moves 0.004 rad) ...
    assert max(abs(b - a) for a, b in zip(yaws, yaws[1:], strict=False)) < 0.01
    # ... and over the cruise (3 .. 3 + 8 pi s, 1 rad/s) it grows by the angle flown:
    # from t = 3.5 to 2.5 + 8 pi, (8 pi - 1) rad = 24.13 rad, almost 4 turns
    gained = traj.sample(2.5 + 8.0 * math.pi).yaw_rad - traj.sample(3.5).yaw_rad
    assert gained == pytest.approx(8.0 * math.pi - 1.0, abs=1e-9)
    # AND during the initial hover it already faces the way it will move: east (clockwise
    # from due north of the centre), plus the 0.03 rad of arc flown until 1 m/s, the
    # threshold; the no-jump check above covers the hand-over
    assert yaws[0] == pytest.approx(math.pi / 2, abs=0.05)
    assert yaws[0] == traj.sample(1.0).yaw_rad
    assert traj.sample(0.0).yaw_rate_rad_s == 0.0


def test_velocity_yaw_holds_at_rest_at_the_end():
    # GIVEN the L polyline: last leg flies east; THEN after the stop yaw holds pi/2
    traj = with_yaw(Polyline(L_SHAPE, 5.0, 2.0, 5.0), AlongVelocity())
    end = traj.sample(traj.duration_s + 1.0)
    assert end.yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)
    assert (end.yaw_rate_rad_s, end.yaw_accel_rad_s2) == (0.0, 0.0)


def test_point_yaw_faces_the_target():
    # GIVEN a circle R = 10 m around the target; THEN the nose points at the centre:
    # yaw = azimuth of the vehicle from the centre + pi, and yaw rate = the orbit rate
    circle = Circle((0.0, 0.0, -10.0), 10.0, 5.0, ramp_s=2.0, cruise_s=20.0)
    traj = with_yaw(circle, PointAt((0.0, 0.0, 0.0)))
    for t in (0.0, 5.0, 10.0, 20.0):
        r = traj.sample(t)
        bearing = math.atan2(-r.position_m[1], -r.position_m[0])
        assert math.remainder(r.yaw_rad - bearing, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    # at cruise (ccw, 5 m/s, R = 10): yaw rate -0.5 rad/s, yaw acceleration 0
    cruise = traj.sample(10.0)
    assert cruise.yaw_rate_rad_s == pytest.approx(-0.5)
    assert cruise.yaw_accel_rad_s2 == pytest.approx(0.0, abs=1e-9)


def test_fixed_yaw_overrides_the_heading():
    traj = with_yaw(Figure8(**FIGURE8), FixedYaw(90.0))
    r = traj.sample(7.0)
    assert (r.yaw_rad, r.yaw_rate_rad_s) == (pytest.approx(math.pi / 2), 0.0)
    assert r.position_m == Figure8(**FIGURE8).sample(7.0).position_m


# --- feasibility ------------------------------------------------------------------------------


def test_feasibility_reports_each_violation():
    # GIVEN the paper's circle: 14.3 m/s, 14.3^2 / 10.2 = 20.05 m/s^2 at cruise, tilt
    # atan(20.05 / 9.81) = 63.9 deg, thrust-to-weight sqrt(20.05^2 + 9.81^2) / 9.81 = 2.28
    circle = Circle((0.0, 0.0, -20.0), 10.2, 14.3, 5.0, 12.0)
    assert check_feasibility(circle, Limits(15.0, 21.0, 65.0), 50.0, 2.0) == []
    problems = check_feasibility(
        circle, Limits(14.0, 20.0, 60.0, max_jerk_m_s3=10.0), vehicle_max_thrust_n=40.0,
        mass_kg=2.0,
    )
    # THEN one line per limit, each naming the peak, its time and the limit
    assert len(problems) == 5, problems
    speed, accel, tilt, jerk, thrust = problems
    assert speed.startswith("peak speed 14.30 m/s at t = ") and "> max_speed_m_s = 14" in speed
    assert accel.startswith("peak acceleration 20.05 m/s^2 at t = ")
    assert tilt.startswith("peak tilt 63.9 deg at t = ") and "max_tilt_deg = 60 deg" in tilt
    assert jerk.startswith("peak jerk ") and "max_jerk_m_s3 = 10" in jerk
    # 40 N / (2 kg * 9.81) = 2.04 available
    assert thrust.startswith("thrust-to-weight needed 2.28 at t = ")
    assert "> available 2.04 (short by 0.24 g over t = " in thrust
    assert thrust.endswith("max thrust 40 N x headroom 1, mass 2 kg)")


class _Cruise(Trajectory):
    """Straight and level at a constant 10 m/s north for 2 s (no acceleration)."""

    duration_s = 2.0

    def _evaluate(self, t_s, tau_s):
        return Reference(t_s, (10.0 * tau_s, 0.0, -10.0), (10.0, 0.0, 0.0))


def test_feasibility_counts_drag_and_the_mixers_headroom():
    # GIVEN 10 m/s level cruise of a 1 kg vehicle with drag c = 0.1 N s^2/m^2: the thrust
    # must supply c v^2 / m = 10 m/s^2 forward and g up, |(10, 9.80665)| / g = 1.4283
    needed = math.hypot(10.0, G_M_S2) / G_M_S2
    assert needed == pytest.approx(1.4283, abs=1e-4)
    limits = Limits(15.0, 20.0, 60.0)
    t_max = 1.45 * G_M_S2  # 1.45 g of thrust
    # THEN without drag it is feasible (1 g needed), with drag too (1.43 < 1.45) ...
    assert check_feasibility(_Cruise(), limits, t_max, 1.0) == []
    assert check_feasibility(_Cruise(), limits, t_max, 1.0,
                             drag_coefficient_n_s2_m2=0.1) == []
    # ... but not when the mixer keeps 10 % for attitude control: 0.9 x 1.45 = 1.305 g
    (line,) = check_feasibility(_Cruise(), limits, t_max, 1.0, drag_coefficient_n_s2_m2=0.1,
                                thrust_headroom=0.9)
    assert line.startswith("thrust-to-weight needed 1.43 at t = ")
    assert "> available 1.30 (short by 0.12 g over t = 0.00 .. 2.00 s" in line
    assert "drag 0.1 N s^2/m^2" in line


def test_feasibility_needs_thrust_and_mass_together():
    with pytest.raises(ValueError, match="must be given together"):
        check_feasibility(Figure8(**FIGURE8), Limits(), vehicle_max_thrust_n=40.0)


def test_limits_are_validated():
    with pytest.raises(ValueError, match="max_tilt_deg = 95 deg must be in 0 .. 90"):
        Limits(max_tilt_deg=95.0)
    with pytest.raises(ValueError, match="max_speed_m_s = 0 must be > 0"):
        Limits(max_speed_m_s=0.0)


# --- factory and profiles -----------------------------------------------------------------------


def test_shipped_profiles_load_and_are_feasible():
    for name in ("figure8", "helix", "waypoints_fast"):
        profile = load_profile(PROFILES / f"{name}.toml")
        assert check_feasibility(profile.trajectory, profile.limits) == [], name
    fast = load_profile(PROFILES / "waypoints_fast.toml")
    speed, _, _ = peaks(fast.trajectory, dt=0.01)
    # THEN the fast plan reaches >= 12 m/s (the tracking test) within 15 m/s
    assert 12.0 <= speed <= fast.limits.max_speed_m_s
    assert fast.limits == Limits(15.0, 15.0, 60.0)
    helix = load_profile(PROFILES / "helix.toml").trajectory
    r = helix.sample(10.0)  # facing the axis: yaw = bearing to (0, 0)
    assert math.remainder(r.yaw_rad - math.atan2(-r.position_m[1], -r.position_m[0]),
                          2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_profile_without_limits_gets_the_defaults():
    assert load_profile(PROFILES / "hover.toml").limits == Limits()


def test_profile_limits_bound_the_waypoint_time_allocation(tmp_path):
    # GIVEN waypoints_fast with max_speed 8 m/s; THEN the peak is at most 8 m/s
    text = (PROFILES / "waypoints_fast.toml").read_text()
    path = tmp_path / "slow.toml"
    path.write_text(text.replace("max_speed_m_s = 15.0", "max_speed_m_s = 8.0"))
    speed, _, _ = peaks(load_profile(path).trajectory, dt=0.01)
    assert 7.9 <= speed <= 8.0


def test_factory_builds_each_new_type_with_yaw_keys():
    common = dict(ramp_s=2.0, cruise_s=5.0)
    fig = build_trajectory({"type": "figure8", "center_m": (0, 0, -5), "half_length_m": 5.0,
                            "half_width_m": 2.0, "speed_m_s": 4.0, "yaw_mode": "velocity",
                            **common})
    assert isinstance(fig.inner, Figure8)
    helix = build_trajectory({"type": "helix", "center_m": (0, 0, -5), "radius_m": 5.0,
                              "speed_m_s": 4.0, "climb_m_s": 1.0, "direction": "cw",
                              "yaw_mode": "point", "yaw_target_m": (0, 0, 0), **common})
    assert isinstance(helix.inner, Helix) and helix.inner.clockwise
    line = build_trajectory({"type": "polyline", "waypoints_m": L_SHAPE, "speed_m_s": 3.0,
                             "ramp_s": 1.0, "yaw_deg": 45.0})
    # default corner acceleration: min(20, 9.81 tan 65 deg = 21.0) = 20 m/s^2
    assert isinstance(line, Polyline) and line.corner_accel_m_s2 == 20.0
    assert line.sample(1.0).yaw_rad == pytest.approx(math.pi / 4)
    circle = build_trajectory({"type": "circle", "center_m": (0, 0, -5), "radius_m": 5.0,
                               "speed_m_s": 4.0, "yaw_mode": "velocity", **common})
    assert isinstance(circle.inner, Circle)


PROFILE_HEAD = "[trajectory]\n"
WAYPOINTS = 'type = "waypoints"\nwaypoints_m = [[0, 0, -5], [10, 0, -5], [10, 10, -5]]\n'


@pytest.mark.parametrize(
    ("body", "key", "message"),
    [
        pytest.param(WAYPOINTS + "speeds_m_s = 50\n", "trajectory.speeds_m_s",
                     "trajectory.speeds_m_s = 50 is out of range (0.1 .. 40 m/s)", id="speed"),
        pytest.param(WAYPOINTS + "speeds_m_s = [5, 50]\n", "trajectory.speeds_m_s[1]",
                     "trajectory.speeds_m_s[1] = 50 is out of range (0.1 .. 40 m/s)",
                     id="speed-item"),
        pytest.param(WAYPOINTS + 'speeds_m_s = "fast"\n', "trajectory.speeds_m_s",
                     "trajectory.speeds_m_s must be a list, got 'fast'", id="speed-kind"),
        pytest.param(WAYPOINTS + "speeds_m_s = [5, 5, 5]\n", "trajectory",
                     "trajectory.speeds_m_s has 3 entries; need one per segment (2)",
                     id="speed-count"),
        pytest.param('type = "waypoints"\nspeeds_m_s = 5\nwaypoints_m = [[0, 0, -5], [1, 2]]\n',
                     "trajectory.waypoints_m[1]",
                     "trajectory.waypoints_m[1] must be a list of 3 numbers, got [1, 2]",
                     id="waypoint-shape"),
        pytest.param('type = "waypoints"\nspeeds_m_s = 5\nwaypoints_m = [[0, 0, -5], '
                     "[0, 0, -5]]\n", "trajectory",
                     "trajectory.waypoints_m[1] = [0.0, 0.0, -5.0] duplicates waypoints_m[0]",
                     id="duplicate"),
        pytest.param('type = "waypoints"\nspeeds_m_s = 5\nwaypoints_m = [[0, 0, -5]]\n',
                     "trajectory", "trajectory.waypoints_m has 1 point(s); need at least 2",
                     id="one-waypoint"),
        pytest.param(WAYPOINTS + 'speeds_m_s = 5\nyaw_mode = "spin"\n', "trajectory.yaw_mode",
                     "trajectory.yaw_mode = 'spin' is not one of 'fixed', 'velocity', 'point'",
                     id="yaw-mode"),
        pytest.param(WAYPOINTS + 'speeds_m_s = 5\nyaw_mode = "point"\n', "trajectory",
                     "trajectory.yaw_target_m is required with yaw_mode = 'point'",
                     id="point-without-target"),
        pytest.param(WAYPOINTS + "speeds_m_s = 5\nyaw_target_m = [1, 2, 3]\n", "trajectory",
                     "trajectory.yaw_target_m is only used with yaw_mode = 'point'",
                     id="target-without-point"),
        pytest.param(WAYPOINTS + "speeds_m_s = 5\n[limits]\nmax_tilt_deg = 95\n",
                     "limits.max_tilt_deg",
                     "limits.max_tilt_deg = 95 is out of range (1 .. 89 deg)", id="tilt"),
        pytest.param(WAYPOINTS + "speeds_m_s = 5\n[limits]\nmax_speed = 5\n",
                     "limits.max_speed",
                     "unknown key 'limits.max_speed' (did you mean 'max_speed_m_s'?",
                     id="limit-key"),
        pytest.param('type = "helix"\ncenter_m = [0, 0, -5]\nradius_m = 5\nspeed_m_s = 4\n'
                     "climb_m_s = 30\nramp_s = 1\ncruise_s = 1\n", "trajectory.climb_m_s",
                     "trajectory.climb_m_s = 30 is out of range (-20 .. 20 m/s)", id="climb"),
        pytest.param('type = "figure8"\ncenter_m = [0, 0, -5]\nhalf_length_m = 5\n'
                     "speed_m_s = 4\nramp_s = 1\ncruise_s = 1\n", "trajectory.half_width_m",
                     "missing required key 'trajectory.half_width_m'", id="figure8-missing"),
        pytest.param('type = "polyline"\nwaypoints_m = [[0, 0, -5], [20000, 0, -5]]\n'
                     "speed_m_s = 4\nramp_s = 1\n", "trajectory.waypoints_m[1]",
                     "trajectory.waypoints_m[1] = [20000, 0, -5] has a component out of range "
                     "(-10000 .. 10000 m)", id="polyline-range"),
    ],
)
def test_invalid_new_profiles_name_file_and_key(tmp_path, body, key, message):
    path = tmp_path / "bad.toml"
    path.write_text(PROFILE_HEAD + body)
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    assert str(info.value).startswith(f"{path}: {message}"), str(info.value)
    assert info.value.key == key
