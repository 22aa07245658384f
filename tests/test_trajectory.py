"""Trajectory generators: closed-form derivatives, timing, continuity, clamping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.trajectory import (
    Circle,
    Hover,
    Step,
    Trajectory,
    build_trajectory,
    smoothstep7,
)
from offboard.types import ZERO3, Reference

# The paper's test circle: 14.3^2 / 10.2 = 20.05 m/s^2 at cruise; timeline
# settle 0..1 s, ramp up 1..6 s, cruise 6..18 s, ramp down 18..23 s, settle 23..24 s.
PAPER = dict(center_m=(0.0, 0.0, -20.0), radius_m=10.2, speed_m_s=14.3, ramp_s=5.0, cruise_s=12.0)

DERIVATIVES = ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "snap_m_s4")


def norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b, strict=True))


def assert_vec_close(actual, expected, abs_tol: float) -> None:
    assert norm(sub(actual, expected)) <= abs_tol, (actual, expected)


def central_difference(traj: Trajectory, t: float, field: str, h: float):
    before = getattr(traj.sample(t - h), field)
    after = getattr(traj.sample(t + h), field)
    return tuple((a - b) / (2.0 * h) for a, b in zip(after, before, strict=True))


# --- smoothstep -------------------------------------------------------------------------


def test_smoothstep7_boundary_values():
    # GIVEN the order-7 smoothstep
    # WHEN evaluated at both ends and the middle
    # THEN S(0)=s(0)=0, s(1)=1, S(1)=1/2, s(1/2)=1/2, s'(1/2)=140/64=2.1875,
    #      and s', s'', s''' vanish at both ends.
    assert smoothstep7(0.0) == (0.0, 0.0, 0.0, 0.0, 0.0)
    integral, value, d1, d2, d3 = smoothstep7(1.0)
    assert (integral, value) == pytest.approx((0.5, 1.0))
    assert (d1, d2, d3) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    _, mid, mid_d1, _, _ = smoothstep7(0.5)
    assert mid == pytest.approx(0.5)
    assert mid_d1 == pytest.approx(2.1875)


@given(st.floats(0.001, 0.999))
def test_smoothstep7_derivatives_match_finite_differences(u):
    # GIVEN S and s with derivatives; WHEN differentiated numerically (h = 1e-6)
    # THEN each returned value is the derivative of the previous one.
    h = 1e-6
    lo, hi = smoothstep7(u - h), smoothstep7(u + h)
    for k in range(4):
        assert (hi[k] - lo[k]) / (2 * h) == pytest.approx(smoothstep7(u)[k + 1], abs=1e-5)


# --- circle -----------------------------------------------------------------------------


circles = st.builds(
    Circle,
    center_m=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 0)),
    radius_m=st.floats(1.0, 50.0),
    speed_m_s=st.floats(0.5, 20.0),
    ramp_s=st.floats(0.5, 10.0),
    cruise_s=st.floats(0.0, 20.0),
    start_angle_rad=st.floats(-math.pi, math.pi),
    clockwise=st.booleans(),
    settle_s=st.floats(0.0, 2.0),
)


@settings(max_examples=300)
@given(circles, st.floats(0.0, 1.0))
def test_circle_derivatives_are_derivatives_of_the_lower_one(circle, fraction):
    # GIVEN any circle and any time in it
    # WHEN each derivative is compared with the central difference (h = 1e-5 s) of the
    #      next lower one
    # THEN they agree to 1e-3 plus 1e-5 relative. The truncation error is h^2/6 times
    #      the next derivative (~1e-9) except across a ramp edge, where the crackle
    #      (d snap / dt) jumps by V s4(0) / T^4 = 840 V / T^4 and the difference of the
    #      jerk is off by up to h/4 of that jump (paper circle: 5e-5 m/s^4).
    t = fraction * circle.duration_s
    h = 1e-5
    edge_error = h * 840.0 * circle.speed_m_s / circle.ramp_s**4
    sample = circle.sample(t)
    for lower, higher in zip(DERIVATIVES, DERIVATIVES[1:], strict=False):
        numeric = central_difference(circle, t, lower, h)
        analytic = getattr(sample, higher)
        assert_vec_close(numeric, analytic, 1e-3 + 1e-5 * norm(analytic) + edge_error)


def test_paper_circle_cruise_speed_and_centripetal_accel():
    # GIVEN the paper's circle; WHEN sampled during the cruise (6 .. 18 s)
    # THEN |v| = 14.3 m/s, |a| = 14.3^2 / 10.2 = 20.05 m/s^2 pointing at the centre,
    #      the radius is 10.2 m and the altitude 20 m (z = -20).
    circle = Circle(**PAPER)
    for t in (6.0, 9.1, 12.0, 17.99):
        ref = circle.sample(t)
        radial = sub(ref.position_m, PAPER["center_m"])
        assert norm(radial) == pytest.approx(10.2)
        assert ref.position_m[2] == -20.0
        assert norm(ref.velocity_m_s) == pytest.approx(14.3)
        assert norm(ref.acceleration_m_s2) == pytest.approx(14.3**2 / 10.2)
        inward = tuple(-x / 10.2 for x in radial)
        accel_dir = tuple(a / norm(ref.acceleration_m_s2) for a in ref.acceleration_m_s2)
        assert_vec_close(accel_dir, inward, 1e-9)
    assert circle.duration_s == pytest.approx(24.0)
    assert circle.max_speed_m_s == pytest.approx(14.3)
    assert circle.max_accel_m_s2 == pytest.approx(20.048, abs=1e-3)


def test_circle_peak_accel_found_on_steep_ramps():
    # GIVEN a slow circle with a hard ramp: 2 m/s over 0.2 s on R = 10 m;
    #      mid-ramp v' = 2 * 2.1875 / 0.2 = 21.9 m/s^2 >> cruise v^2/R = 0.4 m/s^2
    # WHEN its peak acceleration is reported
    # THEN it is the ramp's (about 21.9 m/s^2, v = 1 m/s there adds 0.1^2 inside the root).
    circle = Circle((0, 0, -5), 10.0, 2.0, 0.2, 1.0)
    assert circle.max_accel_m_s2 == pytest.approx(math.hypot(21.875, 0.1), rel=1e-4)


@pytest.mark.parametrize("clockwise, east_sign", [(True, 1.0), (False, -1.0)])
def test_circle_direction_seen_from_above(clockwise, east_sign):
    # GIVEN a circle starting due north of the centre (azimuth 0)
    # WHEN it starts moving
    # THEN clockwise seen from above heads east (+y), counterclockwise west (-y).
    circle = Circle((0, 0, -10), 5.0, 3.0, 1.0, 1.0, clockwise=clockwise, settle_s=0.0)
    assert circle.start_position_m == pytest.approx((5.0, 0.0, -10.0))
    assert math.copysign(1.0, circle.sample(1.5).velocity_m_s[1]) == east_sign


def test_circle_start_angle_places_the_start_point():
    # GIVEN start azimuth 90 deg (east of the centre) and R = 4 m around (1, 2, -3)
    # THEN the start point is (1, 2 + 4, -3).
    circle = Circle((1, 2, -3), 4.0, 1.0, 1.0, 0.0, start_angle_rad=math.pi / 2)
    assert circle.start_position_m == pytest.approx((1.0, 6.0, -3.0))


def test_circle_starts_and_ends_at_rest():
    # GIVEN the paper's circle (settle 0..1 s and 23..24 s)
    # WHEN sampled in the settle phases
    # THEN every derivative is zero and the position is fixed at each end.
    circle = Circle(**PAPER)
    for t in (0.0, 0.5, 1.0, 23.0, 23.5, 24.0):
        ref = circle.sample(t)
        for field in DERIVATIVES[1:]:
            assert_vec_close(getattr(ref, field), ZERO3, 1e-9)
    assert circle.sample(0.5).position_m == circle.start_position_m
    assert circle.sample(23.5).position_m == pytest.approx(circle.end_position_m)
    # Arc flown: 2 ramps of 14.3 * 5 / 2 = 35.75 m plus 14.3 * 12 = 171.6 m -> 243.1 m.
    assert circle.arc_length_m == pytest.approx(243.1)


@pytest.mark.parametrize("boundary_s", [1.0, 6.0, 18.0, 23.0])
def test_circle_accel_jerk_snap_continuous_at_ramp_boundaries(boundary_s):
    # GIVEN the paper's circle and a ramp boundary (1, 6, 18, 23 s)
    # WHEN sampled 1 us either side
    # THEN acceleration, jerk and snap differ by no more than their rates of change
    #      allow (|crackle| < 100 m/s^5 here -> < 1e-3), i.e. no jump.
    circle = Circle(**PAPER)
    before, after = circle.sample(boundary_s - 1e-6), circle.sample(boundary_s + 1e-6)
    for field in ("velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "snap_m_s4"):
        assert_vec_close(getattr(before, field), getattr(after, field), 1e-3)


def test_circle_has_fixed_yaw():
    # GIVEN yaw 30 deg; THEN every sample has yaw 30 deg, zero yaw rate and acceleration.
    circle = Circle(**PAPER, yaw_rad=math.radians(30))
    for t in (-1.0, 0.0, 3.0, 10.0, 30.0):
        ref = circle.sample(t)
        assert (ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_accel_rad_s2) == (
            math.radians(30),
            0.0,
            0.0,
        )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"radius_m": -3.0}, "radius_m"),
        ({"speed_m_s": 0.0}, "speed_m_s"),
        ({"ramp_s": 0.0}, "ramp_s"),
        ({"cruise_s": -1.0}, "cruise_s"),
        ({"center_m": (0.0, 0.0)}, "center_m"),
        ({"center_m": (0.0, math.nan, 0.0)}, "center_m"),
    ],
)
def test_circle_rejects_invalid_arguments_naming_them(kwargs, name):
    # GIVEN one invalid argument; THEN ValueError whose message starts with its name.
    with pytest.raises(ValueError, match=f"^{name}"):
        Circle(**{**PAPER, **kwargs})


# --- step and hover ---------------------------------------------------------------------


def test_step_jumps_at_step_time_with_zero_derivatives():
    # GIVEN a step of (1, 1, 0) m at t = 2 s from (0, 0, -10), 8 s long
    # THEN the position is (0, 0, -10) before 2 s and (1, 1, -10) from 2 s on,
    #      with every derivative zero throughout.
    step = Step((0, 0, -10), (1, 1, 0), step_time_s=2.0, duration_s=8.0)
    assert step.sample(1.999).position_m == (0.0, 0.0, -10.0)
    assert step.sample(2.0).position_m == (1.0, 1.0, -10.0)
    assert step.sample(7.0).position_m == (1.0, 1.0, -10.0)
    for t in (0.0, 1.999, 2.0, 5.0):
        ref = step.sample(t)
        for field in DERIVATIVES[1:]:
            assert getattr(ref, field) == ZERO3
    assert step.start_position_m == (0.0, 0.0, -10.0)
    assert step.end_position_m == (1.0, 1.0, -10.0)


def test_step_time_after_the_end_is_rejected():
    with pytest.raises(ValueError, match="^step_time_s = 9 s must be <= duration_s = 8 s"):
        Step((0, 0, -10), (1, 0, 0), step_time_s=9.0, duration_s=8.0)


def test_hover_is_constant():
    # GIVEN a hover at (1, 2, -10) with yaw 0.5 rad for 10 s
    # THEN every sample, inside and outside 0..10 s, is that position and yaw at rest.
    hover = Hover((1, 2, -10), 10.0, yaw_rad=0.5)
    for t in (-5.0, 0.0, 3.3, 10.0, 100.0):
        assert hover.sample(t) == Reference(t, (1.0, 2.0, -10.0), yaw_rad=0.5)


# --- clamping ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "traj",
    [
        Circle(**PAPER, start_angle_rad=0.3, clockwise=True, settle_s=0.0),
        Step((0, 0, -10), (1, 1, 0), 2.0, 8.0, yaw_rad=0.2),
        Hover((0, 0, -10), 10.0, yaw_rad=-0.4),
    ],
    ids=["circle", "step", "hover"],
)
def test_sampling_outside_the_trajectory_clamps(traj):
    # GIVEN any trajectory (the circle with settle 0, so its ends are the ramp edges)
    # WHEN sampled before 0 and after the end
    # THEN before 0 it is the t = 0 sample; after the end the final position and yaw
    #      with zero derivatives; t_s is always the time asked for.
    first, last = traj.sample(0.0), traj.sample(traj.duration_s)
    early = traj.sample(-3.0)
    assert early.t_s == -3.0
    assert early == Reference(-3.0, *[getattr(first, f) for f in Reference.__slots__[1:]])
    late = traj.sample(traj.duration_s + 7.0)
    assert late == Reference(traj.duration_s + 7.0, last.position_m, yaw_rad=last.yaw_rad)
    assert traj.end_position_m == last.position_m


# --- factory ----------------------------------------------------------------------------


def test_build_trajectory_maps_profile_keys():
    # GIVEN a circle table in profile units (degrees, "cw")
    # THEN the circle has the angles in radians and runs clockwise.
    spec = {
        "type": "circle",
        "center_m": (0.0, 0.0, -20.0),
        "radius_m": 10.2,
        "speed_m_s": 14.3,
        "ramp_s": 5.0,
        "cruise_s": 12.0,
        "start_angle_deg": 90.0,
        "direction": "cw",
        "yaw_deg": 180.0,
        "settle_s": 0.5,
    }
    circle = build_trajectory(spec)
    assert isinstance(circle, Circle)
    assert circle.start_angle_rad == pytest.approx(math.pi / 2)
    assert circle.yaw_rad == pytest.approx(math.pi)
    assert circle.clockwise and circle.settle_s == 0.5
    hover = build_trajectory({"type": "hover", "position_m": (0, 0, -5), "duration_s": 3.0})
    assert isinstance(hover, Hover) and hover.duration_s == 3.0


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"type": "spiral"}, "trajectory.type = 'spiral' is not one of 'hover', 'circle'"),
        ({"type": "hover", "duration_s": 1.0}, "missing required key 'trajectory.position_m'"),
        (
            {
                "type": "step",
                "start_m": (0, 0, 0),
                "offset_m": (1, 0, 0),
                "step_time_s": 9.0,
                "duration_s": 8.0,
            },
            "trajectory.step_time_s = 9 s must be <= duration_s",
        ),
    ],
)
def test_build_trajectory_errors_name_the_dotted_key(spec, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        build_trajectory(spec, "trajectory")


# --- cost -------------------------------------------------------------------------------




# --- pause and continue: Retimed -----------------------------------------------------------

def _paper_circle_cruising_paused(pause_at_s: float = 8.0) -> tuple:
    from offboard.trajectory.retime import Retimed

    base = Circle(**PAPER)
    r = Retimed(base, 6.0)
    return base, r, r.pause(pause_at_s)


def test_retimed_without_a_pause_is_its_base():
    from offboard.trajectory.retime import Retimed

    base = Circle(**PAPER)
    r = Retimed(base, 6.0)
    for t in (0.0, 3.3, 12.0, 23.9):
        assert r.sample(t) == base.sample(t)
    assert not r.done(base.duration_s - 1e-6) and r.done(base.duration_s)


def test_pause_ramp_takes_the_stated_time_and_stops_half_a_ramp_ahead():
    # GIVEN the paper's circle at cruise (14.3 m/s), paused at t = 8 s with 6 m/s^2
    base, r, ramp_s = _paper_circle_cruising_paused()
    # THEN the ramp lasts 2.1875 x 14.3 / 6 s (the smoothstep's peak slope 35/16) and the
    # clock stops after covering half of it (a symmetric ramp from 1 to 0): at tau = 8 + T/2
    assert ramp_s == pytest.approx(35.0 / 16.0 * 14.3 / 6.0, rel=1e-3)
    held = base.sample(8.0 + ramp_s / 2.0).position_m
    for t in (8.0 + ramp_s, 8.0 + ramp_s + 5.0, 100.0):
        s = r.sample(t)
        assert_vec_close(s.position_m, held, 1e-9)
        assert norm(s.velocity_m_s) < 1e-9 and norm(s.acceleration_m_s2) < 1e-9
    assert not r.done(100.0)  # paused: the leg never ends


@pytest.mark.parametrize("field_pair", [("position_m", "velocity_m_s"),
                                        ("velocity_m_s", "acceleration_m_s2"),
                                        ("acceleration_m_s2", "jerk_m_s3"),
                                        ("jerk_m_s3", "snap_m_s4")])
def test_retimed_derivatives_are_derivatives_through_pause_and_continue(field_pair):
    # GIVEN a pause at 8 s and a continue 3 s after the stop
    base, r, ramp_s = _paper_circle_cruising_paused()
    t_resume = 8.0 + ramp_s + 3.0
    resume_s = r.resume(t_resume)
    lower, upper = field_pair
    # THEN each derivative is the finite difference of the one below, in and out of both
    # ramps (the chain rule in the module docstring, checked numerically)
    h = 1e-4
    for t in np.linspace(7.5, t_resume + resume_s + 0.5, 37):
        scale = max(1.0, norm(getattr(r.sample(t), upper)))
        assert_vec_close(central_difference(r, t, lower, h), getattr(r.sample(t), upper),
                         2e-4 * scale)


def test_pause_decelerates_along_the_path_within_the_limit_and_continue_resumes_at_speed():
    base, r, ramp_s = _paper_circle_cruising_paused()
    # THEN along the path (the base's direction of travel) the deceleration never exceeds
    # 6 m/s^2; every sample stays on the circle (radius 10.2 m about its centre)
    for t in np.linspace(8.0, 8.0 + ramp_s, 200):
        s = r.sample(t)
        dist = math.hypot(s.position_m[0] - PAPER["center_m"][0],
                          s.position_m[1] - PAPER["center_m"][1])
        assert dist == pytest.approx(10.2, abs=1e-9)
        tangent = base.sample(r.tau(t)).velocity_m_s
        along = sum(a * u for a, u in zip(s.acceleration_m_s2, tangent, strict=True))
        along /= norm(tangent)
        assert along >= -6.0 * (1 + 1e-9)
    # WHEN it continues, THEN after the ramp it plays the base again at full speed
    t_resume = 20.0
    resume_s = r.resume(t_resume)
    tau_resumed = r.tau(t_resume + resume_s)
    s = r.sample(t_resume + resume_s + 1.0)
    b = base.sample(tau_resumed + 1.0)
    for name in DERIVATIVES:
        assert_vec_close(getattr(s, name), getattr(b, name), 1e-9)
