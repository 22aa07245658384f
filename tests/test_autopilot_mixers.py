"""The plant's mixers are the autopilots' own: PX4's ControlAllocationSequentialDesaturation
(MC_AIRMODE 0) and ArduPilot's AP_MotorsMatrix::output_armed_stabilizing, each on the
plant's quad X (motors 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW).

Every expected value below is worked by hand from the autopilots' algorithms (the steps are
in the comments), not taken from the code under test.
"""

from __future__ import annotations

import math

import pytest

from offboard.config.controller import load_controller_config
from sitl_plant.autopilot import make_autopilot
from sitl_plant.autopilot.ardupilot import (
    NO_LIMITS,
    MotorLimits,
    RateController,
    output_armed_stabilizing,
)
from sitl_plant.autopilot.px4 import sequential_desaturation
from sitl_plant.physics import load_vehicle

R2 = math.sqrt(0.5)
VEHICLE = load_vehicle("x390")
CFG = load_controller_config()


# -- PX4: ControlAllocationSequentialDesaturation, airmode off -----------------------------

def test_px4_unsaturated_is_the_normalized_inverse():
    # GIVEN roll 0.1 at collective 0.5: each motor 0.5 -+ 0.1 / sqrt 2, nothing saturates
    motors, unallocated = sequential_desaturation((0.1, 0.0, 0.0), 0.5)
    assert motors == pytest.approx([0.5 - 0.1 * R2, 0.5 + 0.1 * R2, 0.5 + 0.1 * R2,
                                    0.5 - 0.1 * R2])
    assert unallocated == (0.0, 0.0, 0.0)


def test_px4_reduces_thrust_to_keep_roll_near_full_thrust():
    # GIVEN roll 0.5 at collective 0.9: motors 2 and 3 would be 0.9 + 0.354 = 1.254
    motors, unallocated = sequential_desaturation((0.5, 0.0, 0.0), 0.9)
    # THEN thrust (only ever reduced) comes down by 0.254: motors 1 - 2 x 0.354 and 1
    assert motors == pytest.approx([1.0 - 2 * 0.5 * R2, 1.0, 1.0, 1.0 - 2 * 0.5 * R2])
    assert sum(motors) / 4 == pytest.approx(1.0 - 0.5 * R2)  # collective 0.646 < 0.9
    assert unallocated == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)  # roll kept in full


def test_px4_airmode_off_never_raises_thrust_and_gives_up_roll():
    # GIVEN roll 0.5 at collective 0.1: motors 1 and 4 would be 0.1 - 0.354 < 0
    motors, unallocated = sequential_desaturation((0.5, 0.0, 0.0), 0.1)
    # THEN thrust is not raised (the thrust step's gain is negative: skipped) and roll is
    #      cut to what collective 0.1 allows, 0.1 sqrt 2 = 0.141: motors (0, 0.2, 0.2, 0)
    assert motors == pytest.approx([0.0, 0.2, 0.2, 0.0], abs=1e-12)
    assert unallocated == pytest.approx((0.5 - 0.1 / R2, 0.0, 0.0))


def test_px4_yaw_is_mixed_last_within_a_15_percent_margin_then_thrust_gives_way():
    # GIVEN yaw 0.3 at collective 0.9: motors 1, 2 at 1.2, motors 3, 4 at 0.6
    motors, unallocated = sequential_desaturation((0.0, 0.0, 0.3), 0.9)
    # THEN yaw is cut to fit 1.15 (-0.05: 1.15, 1.15, 0.65, 0.65), then thrust comes down
    #      by 0.15: (1, 1, 0.5, 0.5), yaw 0.25 of 0.3
    assert motors == pytest.approx([1.0, 1.0, 0.5, 0.5])
    assert unallocated == pytest.approx((0.0, 0.0, 0.05))
    # AND within the margin thrust alone gives way: yaw 0.12 at full thrust is kept
    motors, unallocated = sequential_desaturation((0.0, 0.0, 0.12), 1.0)
    assert motors == pytest.approx([1.0, 1.0, 0.76, 0.76])
    assert unallocated == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_px4_rate_loop_sees_the_mixers_saturation_by_axis_and_sign():
    # GIVEN PX4's autopilot and a roll demand the mixer cannot give at low thrust
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    ap._mix(0.1, (0.5, 0.0, 0.0))
    # THEN roll is saturated positive only (control_allocator_status -> MulticopterRateControl)
    assert ap.rate_controller.saturation == ((True, False, False), (False, False, False))
    ap._mix(0.1, (-0.5, 0.0, 0.0))
    assert ap.rate_controller.saturation == ((False, False, False), (True, False, False))
    ap._mix(0.5, (0.1, 0.0, 0.0))
    assert ap.rate_controller.saturation == ((False,) * 3, (False,) * 3)


# -- ArduPilot: AP_MotorsMatrix::output_armed_stabilizing -------------------------------------

def test_ardupilot_unsaturated_is_its_factor_matrix():
    # GIVEN roll 0.2 at throttle 0.5 (factors +-0.5): 0.5 -+ 0.1
    motors, limits = output_armed_stabilizing(0.2, 0.0, 0.0, 0.5, 0.5, 0.2)
    assert motors == pytest.approx((0.4, 0.6, 0.6, 0.4))
    assert limits == NO_LIMITS


def test_ardupilot_lowers_throttle_below_demand_for_full_roll():
    # GIVEN roll 1 at throttle 0.9: best throttle for attitude 0.5, roll spans 0..1 there;
    #       raising it by 0.4 would pass 1 on motors 2, 3
    motors, limits = output_armed_stabilizing(1.0, 0.0, 0.0, 0.9, 0.9, 0.2)
    # THEN throttle stays at 0.5 (thr_adj 0, throttle_upper) and roll is kept in full
    assert motors == pytest.approx((0.0, 1.0, 1.0, 0.0))
    assert limits == MotorLimits(throttle_upper=True)


def test_ardupilot_scales_roll_pitch_yaw_together_when_they_span_more_than_the_range():
    # GIVEN roll 1 and pitch 1 at 0.5: motor 3 +1, motor 4 -1 (span 2)
    motors, limits = output_armed_stabilizing(1.0, 1.0, 0.0, 0.5, 0.5, 0.2)
    # THEN rpy_scale 1/2: motors 0.5 + (0, 0, 0.5, -0.5), every attitude axis limited
    assert motors == pytest.approx((0.5, 0.5, 1.0, 0.0))
    assert limits == MotorLimits(roll=True, pitch=True, yaw=True)


def test_ardupilot_yaw_keeps_mot_yaw_headroom_against_full_roll():
    # GIVEN yaw 1 on top of roll 1 at 0.5: no room left for yaw (motors 2 and 4 at the
    #       bounds), so yaw gets MOT_YAW_HEADROOM 200 = 0.2
    motors, limits = output_armed_stabilizing(1.0, 0.0, 1.0, 0.5, 0.5, 0.2)
    # THEN rpy = (-0.4, 0.6, 0.4, -0.6), span 1.2: scaled by 1/1.2 about 0.5
    k = 1.0 / 1.2
    assert motors == pytest.approx((0.5 - 0.4 * k, 0.5 + 0.6 * k, 0.5 + 0.4 * k, 0.5 - 0.6 * k))
    assert limits.yaw and limits.roll and limits.pitch


def test_ardupilot_raises_throttle_for_roll_only_up_to_throttle_avg_max():
    # GIVEN roll 1 at throttle 0.1, hover 0.4, ATC_THR_MIX_MAX 0.5: throttle_avg_max =
    #       max(0.1, 0.1 x 0.5 + 0.4 x 0.5) = 0.25
    motors, limits = output_armed_stabilizing(1.0, 0.0, 0.0, 0.1, 0.25, 0.2)
    # THEN roll is scaled to 0.25 / 0.5 = 1/2 and the average throttle raised to 0.25
    assert motors == pytest.approx((0.0, 0.5, 0.5, 0.0))
    assert sum(motors) / 4 == pytest.approx(0.25)
    assert limits.roll and limits.pitch


def test_ardupilot_rate_pid_integrator_only_shrinks_on_a_limited_axis():
    # GIVEN ArduPilot's rate loop with a roll integrator of +0.1 and the roll axis limited
    vehicle = load_vehicle("arducopter_sitl_quad")
    ap = make_autopilot("ardupilot", vehicle, CFG, seed=0)
    rc = RateController(vehicle)
    params = {**ap.params, "ATC_ACCEL_R_MAX": 0.0}  # no shaping: the error is the command's
    rc._integ = [0.1, 0.0, 0.0]
    rc.limits = MotorLimits(roll=True, pitch=True, yaw=True)
    # WHEN the error would grow it (a roll-rate command of 10 rad/s, far above gyro noise)
    rc.update((10.0, 0.0, 0.0), ap.measurement, params, 0.001)
    # THEN it holds; a command the other way shrinks it (AC_PID::update_i)
    assert rc._integ[0] == 0.1
    rc.reset()
    rc._integ = [0.1, 0.0, 0.0]
    rc.limits = MotorLimits(roll=True, pitch=True, yaw=True)
    rc.update((-10.0, 0.0, 0.0), ap.measurement, params, 0.001)
    assert rc._integ[0] < 0.1
    # AND unlimited, it grows
    rc.reset()
    rc._integ = [0.1, 0.0, 0.0]
    rc.update((10.0, 0.0, 0.0), ap.measurement, params, 0.001)
    assert rc._integ[0] > 0.1
