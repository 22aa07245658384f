"""PX4's position and attitude laws as the plant flies them (``sitl_plant/autopilot/
px4_control.py``): each expected value is worked by hand from PositionControl.cpp,
ControlMath.cpp and AttitudeControl.cpp with PX4's defaults, not taken from the code."""

from __future__ import annotations

import math

import pytest

from offboard.control.rotation import q_body_z, q_from_euler, q_to_euler
from sitl_plant.autopilot.px4_control import (
    ATTITUDE_DEFAULTS,
    ONE_G_M_S2,
    PositionControl,
    attitude_control,
    constrain_xy,
    limit_tilt,
)

HOVER = 0.5
DT = 0.004
ZERO = (0.0, 0.0, 0.0)


def _once(pos_sp, vel=ZERO, vel_ff=ZERO, acc_ff=ZERO, yaw=0.0):
    pc = PositionControl(HOVER, math.radians(45.0))
    return pc.update(ZERO, vel, pos_sp, vel_ff, acc_ff, yaw, 0.0, DT)


def test_at_the_setpoint_it_asks_hover_thrust_level_at_the_yaw_setpoint():
    sp = _once(ZERO, yaw=0.5)
    assert sp.thrust == pytest.approx(HOVER)
    assert q_to_euler(sp.attitude_q) == pytest.approx((0.0, 0.0, 0.5), abs=1e-12)


def test_one_metre_north_tilts_the_nose_down_by_the_cascade_gains():
    # GIVEN 1 m north of the vehicle at rest: velocity setpoint MPC_XY_P 0.95 m/s, then
    #       acceleration MPC_XY_VEL_P_ACC 1.8 x 0.95 = 1.71 m/s^2 (the integrator starts at 0)
    sp = _once((1.0, 0.0, 0.0))
    a = 1.8 * 0.95
    # THEN body z leans by atan(1.71 / g) forward (pitch down, nose north) and the thrust
    #      is the hover thrust over cos(tilt), the vertical kept at 1 g
    tilt = math.atan2(a, ONE_G_M_S2)
    roll, pitch, yaw = q_to_euler(sp.attitude_q)
    assert (roll, pitch, yaw) == pytest.approx((0.0, -tilt, 0.0), abs=1e-12)
    assert sp.thrust == pytest.approx(HOVER / math.cos(tilt))
    assert sp.accel_m_s2 == pytest.approx((a, 0.0, 0.0))


def test_tilt_is_limited_to_mpc_tiltmax_air():
    # GIVEN 10 m east: acceleration 1.8 x 9.5 = 17.1 m/s^2 wants 60 deg of tilt
    sp = _once((0.0, 10.0, 0.0))
    # THEN body z is held at 45 deg, in the same vertical plane (roll right, towards east)
    bz = q_body_z(sp.attitude_q)
    assert math.degrees(math.acos(bz[2])) == pytest.approx(45.0)
    assert bz[0] == pytest.approx(0.0, abs=1e-12) and bz[1] < 0.0  # thrust (-bz) east
    assert sp.thrust == pytest.approx(HOVER / math.cos(math.radians(45.0)))


def test_vertical_first_within_mpc_thr_max_keeping_the_horizontal_margin():
    # GIVEN a 10 m climb and 1 m north: vertical acceleration -4 x 3 (MPC_Z_VEL_MAX_UP)
    #       = -12 m/s^2 asks thrust_z = -12 x 0.5 / g - 0.5 = -1.112, more than MPC_THR_MAX
    sp = _once((1.0, 0.0, -10.0))
    # THEN the vertical gets sqrt(1 - m^2), m = min(horizontal, MPC_THR_XY_MARG 0.3), and
    #      the horizontal what is left of 1: the whole vector has length MPC_THR_MAX
    assert sp.thrust == pytest.approx(1.0)
    bz = q_body_z(sp.attitude_q)
    horizontal = math.hypot(bz[0], bz[1])
    # horizontal thrust asked: the tilt of 1.71 m/s^2 times the vertical thrust asked
    asked_xy = 1.8 * 0.95 / ONE_G_M_S2 * (12.0 * HOVER / ONE_G_M_S2 + HOVER)
    assert asked_xy < 0.3
    assert horizontal == pytest.approx(asked_xy)  # within the margin: kept in full


def test_constrain_xy_keeps_the_position_term_and_cuts_the_feed_forward():
    assert constrain_xy((3.0, 0.0), (0.0, 4.0), 10.0) == pytest.approx((3.0, 4.0))
    assert constrain_xy((15.0, 0.0), (0.0, 4.0), 12.0) == pytest.approx((12.0, 0.0))
    # |(3, 0) + s (0, 1)| = 5: s = 4
    assert constrain_xy((3.0, 0.0), (0.0, 10.0), 5.0) == pytest.approx((3.0, 4.0))


def test_limit_tilt_turns_in_the_vertical_plane():
    c = math.cos(math.radians(60.0))
    s = math.sin(math.radians(60.0))
    out = limit_tilt((s * 0.6, s * 0.8, c), math.radians(30.0))
    assert out == pytest.approx((0.5 * 0.6, 0.5 * 0.8, math.cos(math.radians(30.0))))
    assert limit_tilt((0.0, 0.0, 1.0), 0.1) == (0.0, 0.0, 1.0)


def test_px4_attitude_law_is_mc_att_controls_with_its_defaults():
    # GIVEN PX4's defaults: MC_ROLL_P 4.0 (PX4 main of July 2025, as PX4 SITL reads it),
    #       MC_YAW_P 2.8, MC_YAW_WEIGHT 0.4, MC_ROLLRATE_MAX 220 deg/s (mc_att_control_params.c)
    params = ATTITUDE_DEFAULTS
    level = (1.0, 0.0, 0.0, 0.0)
    # THEN a 0.1 rad roll error asks 4.0 x 2 sin(0.05) rad/s of roll rate, nothing else
    roll = attitude_control(level, q_from_euler(0.1, 0.0, 0.0), 0.0, params)
    assert roll == pytest.approx((4.0 * 2 * math.sin(0.05), 0.0, 0.0), abs=1e-12)
    # AND a 0.2 rad yaw error: the weight takes 0.4 of the angle and P is divided by it,
    #     7 x 2 sin(0.04) = 0.560 rad/s (small-angle: MC_YAW_P x error)
    yaw = attitude_control(level, q_from_euler(0.0, 0.0, 0.2), 0.0, params)
    assert yaw == pytest.approx((0.0, 0.0, 2.8 / 0.4 * 2 * math.sin(0.04)), abs=1e-12)
    # AND a 1.5 rad roll error (4 x 2 sin(0.75) = 5.45 rad/s asked) is limited to 220 deg/s
    #     (3.84 rad/s); the yaw-rate feed-forward adds
    big = attitude_control(level, q_from_euler(1.5, 0.0, 0.0), 0.5, params)
    assert big == pytest.approx((math.radians(220.0), 0.0, 0.5), abs=1e-12)
