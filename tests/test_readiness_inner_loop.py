"""The companion's start-up readiness and the autopilot inner-loop description, as pure
logic (the flights against the plant and real ArduCopter SITL exercise them end to end).

Expected values are worked from the MAVLink enums and ArduPilot's formulas in comments.
"""

from __future__ import annotations

import asyncio
import math

import pytest

from offboard.companion.inner_loop import InnerLoop, InnerLoopError, prepare_inner_loop
from offboard.companion.readiness import estimator_waits
from offboard.companion.vehicle import AutopilotStatus
from offboard.mavlink.dialect import Flavor

PREARM = 0x10000000
GPS = 0x20


def _status(**kw) -> AutopilotStatus:
    base = dict(flavor=Flavor.ARDUPILOT, system_status=3, sensors_present=PREARM | GPS,
                sensors_enabled=PREARM | GPS, sensors_health=PREARM | GPS,
                estimator_flags=831, gps_fix_type=6)
    return AutopilotStatus(**(base | kw))


def test_ready_when_everything_reports_healthy():
    # 831 = 1|2|4|8|16|32|256|512: attitude, velocities, positions, predictions
    assert estimator_waits(_status(), position_age_s=0.01) == []


def test_arducopter_sitl_before_its_ekf_has_a_position():
    # GIVEN what ArduCopter SITL reports 10-40 s after start (measured): EKF flags 167 =
    # 1|2|4|32|128 (no horizontal position, constant-position mode), pre-arm failing, no
    # LOCAL_POSITION_NED yet
    waits = estimator_waits(_status(estimator_flags=167, sensors_health=GPS), math.inf)
    assert waits == [
        "LOCAL_POSITION_NED (no local position estimate yet)",
        "EKF_STATUS_REPORT flags 0xa7: no horizontal position, constant-position mode",
        "SYS_STATUS pre-arm checks not passing",
    ]


def test_booting_and_gps_fix_waited_for():
    waits = estimator_waits(_status(system_status=1, gps_fix_type=1), 0.01)
    assert waits == ["autopilot booting (HEARTBEAT system_status 1)",
                     "GPS 3-D fix (GPS_RAW_INT fix_type 1)"]


def test_flag_1024_means_uninitialized_on_ardupilot_and_gps_glitch_on_px4():
    # EKF_STATUS_FLAGS 1024 = EKF_UNINITIALIZED; ESTIMATOR_STATUS_FLAGS 1024 = GPS_GLITCH
    apm = estimator_waits(_status(estimator_flags=831 | 1024), 0.01)
    px4 = estimator_waits(_status(flavor=Flavor.PX4, estimator_flags=831 | 1024), 0.01)
    assert apm == ["EKF_STATUS_REPORT flags 0x73f: uninitialized"]
    assert px4 == ["ESTIMATOR_STATUS flags 0x73f: GPS glitch"]


def _px4(**kw) -> AutopilotStatus:
    # PX4 SITL on the ground with a GPS fix (measured): ESTIMATOR_STATUS flags 0x3ff, GPS
    # present; PX4 never sets MAV_SYS_STATUS_PREARM_CHECK present (SYS_STATUS.hpp)
    base = dict(flavor=Flavor.PX4, system_status=3, sensors_present=GPS,
                sensors_enabled=GPS, sensors_health=GPS | PREARM, estimator_flags=0x3FF,
                gps_fix_type=3)
    return AutopilotStatus(**(base | kw))


def test_px4_at_rest_is_ready_though_ekf2_says_constant_position():
    # 0x3ff includes CONST_POS_MODE (128), which EKF2 sets for vehicle_at_rest
    assert estimator_waits(_px4(), position_age_s=0.01) == []


def test_px4_uninit_means_its_preflight_checks_fail_not_booting():
    # HEARTBEAT.hpp: STANDBY only with pre_flight_checks_pass; UNINIT otherwise (no BOOT)
    assert estimator_waits(_px4(system_status=0), 0.01) == [
        "PX4 pre-flight checks failing (HEARTBEAT system_status UNINIT)"]
    assert estimator_waits(_px4(system_status=4), 0.01) == []  # armed: ACTIVE


def test_px4_disarmed_in_offboard_needs_our_stream_for_its_checks():
    # GIVEN PX4 disarmed in OFFBOARD (where it is after our LAND: UserModeIntention) and
    #       UNINIT, because canArm(OFFBOARD) needs a setpoint stream
    from offboard.companion.readiness import px4_needs_our_stream
    from offboard.mavlink.dialect import Mode

    st = _px4(system_status=0, mode=Mode.OFFBOARD)
    # THEN the companion must stream for PX4's checks to mean anything, and waits for them
    assert px4_needs_our_stream(st)
    assert estimator_waits(st, 0.01) == [
        "PX4 pre-flight checks failing (HEARTBEAT system_status UNINIT)"]
    # AND not in another mode, nor armed, nor on ArduPilot
    assert not px4_needs_our_stream(_px4(mode=Mode.HOLD))
    assert not px4_needs_our_stream(_px4(mode=Mode.OFFBOARD, armed=True))
    assert not px4_needs_our_stream(_status(mode=Mode.OFFBOARD))


def test_px4_dead_reckoning_on_a_fake_position_is_not_ready():
    # GIVEN EKF2 without horizontal aiding (no GPS yet): fake_pos sets CONST_POS_MODE and
    #       PRED_POS_HORIZ_REL (256) and the positions are cleared: 0x3ff & ~(8|16|256|512)
    waits = estimator_waits(_px4(estimator_flags=0x3FF & ~(8 | 16 | 256 | 512)), 0.01)
    assert waits == ["ESTIMATOR_STATUS flags 0xe7: no horizontal aiding, no horizontal "
                     "position"]


def test_angle_boost_divided_out_exactly_down_to_84_deg():
    loop = InnerLoop(0.4, angle_boost=True)
    # ArduPilot multiplies by clamp(10 c, 0, 1) / clamp(c, 0.1, 1): at 60 deg c = 0.5, so
    # sending 0.3 * 0.5 = 0.15 makes it apply 0.15 / 0.5 = 0.3
    assert loop.thrust_to_send(0.3, 0.5) == pytest.approx(0.15)
    assert loop.thrust_to_send(0.3, 0.05) == pytest.approx(0.03)  # clamped at c = 0.1
    assert InnerLoop(0.4).thrust_to_send(0.3, 0.5) == 0.3  # no boost: unchanged


class _Params:
    """An autopilot's parameter store, as ArduCopter SITL's defaults."""

    def __init__(self, values: dict[str, float]) -> None:
        self.values = dict(values)

    async def read_param(self, name: str) -> float:
        return self.values[name]

    async def write_param(self, name: str, value: float, integer: bool) -> float:
        self.values[name] = float(value)
        return float(value)


ARDUCOPTER = {"MOT_THST_HOVER": 0.39, "GUID_OPTIONS": 8, "GUID_TIMEOUT": 3.0,
              "ATC_ANGLE_BOOST": 1, "ATC_ACCEL_R_MAX": 110000, "ATC_ACCEL_P_MAX": 110000,
              "ATC_ACCEL_Y_MAX": 27000, "ATC_RATE_R_MAX": 0, "ATC_RATE_P_MAX": 0,
              "ATC_RATE_Y_MAX": 0}


def test_arducopter_defaults_read_not_changed_without_configure():
    log: list[str] = []
    p = _Params(ARDUCOPTER)
    loop = asyncio.run(prepare_inner_loop(p, Flavor.ARDUPILOT, False, log.append))
    # 110000 cdeg/s^2 = 1100 deg/s^2 = 19.2 rad/s^2; 27000 -> 4.71 rad/s^2; rates: none
    assert loop.max_accel_rad_s2 == pytest.approx((19.199, 19.199, 4.712), abs=1e-3)
    assert loop.max_rate_rad_s == (math.inf, math.inf, math.inf)
    assert loop.angle_boost and loop.hover_thrust == 0.39 and loop.changes == ()
    assert p.values == ARDUCOPTER
    assert any("WARNING: GUID_TIMEOUT = 3 s" in line for line in log)


def test_configure_sets_full_performance_and_records_each_change():
    p = _Params(ARDUCOPTER | {"GUID_OPTIONS": 0})
    loop = asyncio.run(prepare_inner_loop(p, Flavor.ARDUPILOT, True, lambda _l: None))
    assert [(c.name, c.old, c.new) for c in loop.changes] == [
        ("GUID_OPTIONS", 0, 8), ("GUID_TIMEOUT", 3.0, pytest.approx(0.3)),
        ("ATC_ANGLE_BOOST", 1, 0), ("ATC_ACCEL_R_MAX", 110000, 0),
        ("ATC_ACCEL_P_MAX", 110000, 0)]
    assert not loop.angle_boost
    assert loop.max_accel_rad_s2[:2] == (math.inf, math.inf)


def test_guid_options_without_thrust_bit_refused_without_configure():
    with pytest.raises(InnerLoopError, match="GUID_OPTIONS = 0: bit 3"):
        asyncio.run(prepare_inner_loop(_Params(ARDUCOPTER | {"GUID_OPTIONS": 0}),
                                       Flavor.ARDUPILOT, False, lambda _l: None))


def test_sqrt_controller_matches_ardupilots_formula():
    from offboard.control.attitude import sqrt_controller

    # p = 4.5, limit 9.6 rad/s^2: linear up to 9.6 / 4.5^2 = 0.474 rad; beyond it
    # sqrt(2 * 9.6 * (1.0 - 0.23704)) = sqrt(14.6489) = 3.82738 rad/s at 1 rad of error
    assert sqrt_controller(0.2, 4.5, 9.6) == pytest.approx(0.9)
    assert sqrt_controller(1.0, 4.5, 9.6) == pytest.approx(3.82738, abs=1e-5)
    assert sqrt_controller(-1.0, 4.5, 9.6) == pytest.approx(-3.82738, abs=1e-5)
    assert sqrt_controller(1.0, 4.5, math.inf) == 4.5  # no limit: plain P


def test_plant_output_stage_inverts_the_autopilots_curve_not_the_true_one():
    from offboard.config.controller import load_controller_config
    from sitl_plant.autopilot import make_autopilot
    from sitl_plant.physics import load_vehicle

    v = load_vehicle("x390")  # true curve f = 0.65, r_max 1400 rad/s
    ap = make_autopilot("px4", v, load_controller_config())
    asked = (0.2832,) * 4  # the mixer asks each motor for 28.32 % of its thrust
    # THR_MDL_FAC = f: the inversion is exact, the rotor gets what the mixer asked
    assert ap._motor_outputs(asked)[0] == pytest.approx(1400.0 * math.sqrt(0.2832))
    # THR_MDL_FAC = 0 (linear model of a curved motor): actuator a = 0.2832, true thrust
    # 0.65 a^2 + 0.35 a = 0.1513 of the maximum: 53 % of what was asked
    assert ap.set_param("THR_MDL_FAC", 0.0)
    out = ap._motor_outputs(asked)[0]
    assert (out / 1400.0) ** 2 == pytest.approx(0.65 * 0.2832**2 + 0.35 * 0.2832, rel=1e-9)


def test_command_low_pass_is_two_equal_first_order_stages():
    from offboard.control.attitude import CommandLowPass

    # GIVEN a 10 Hz filter at 250 Hz: each stage y += a (x - y), a = 1 - exp(-2 pi 10 / 250)
    a = 1.0 - math.exp(-2.0 * math.pi * 10.0 / 250.0)
    b = 1.0 - a
    f = CommandLowPass(10.0)
    assert f.update((0.0, 0.0, 0.0), 0.004) == (0.0, 0.0, 0.0)  # first sample passes
    # WHEN a unit step follows, THEN the cascade's closed form: y1[n] = 1 - b^n and
    # y2[n] = sum_k a b^(n-k) (1 - b^k) = 1 - b^n - n a b^n
    for n in range(1, 40):
        y = f.update((1.0, -2.0, 0.5), 0.004)
        expect = 1.0 - b**n - n * a * b**n
        assert y == pytest.approx((expect, -2.0 * expect, 0.5 * expect), rel=1e-9)
    # an infinite cut-off is no filter (the paper's law, unshaped autopilots)
    g = CommandLowPass(math.inf)
    assert g.update((3.0, 1.0, 2.0), 0.004) == (3.0, 1.0, 2.0)
    assert g.update((-3.0, 0.0, 9.0), 0.004) == (-3.0, 0.0, 9.0)


def test_shaped_inner_loop_turns_the_command_filter_on_for_every_controller():
    from offboard.config.controller import load_controller_config
    from offboard.control.attitude import SHAPED_COMMAND_LPF_HZ
    from offboard.control.cascade import for_inner_loop

    cfg = load_controller_config()
    assert cfg.attitude.command_lpf_hz == math.inf and cfg.pid.command_lpf_hz == math.inf
    inf3 = (math.inf,) * 3
    px4 = for_inner_loop(cfg, (3.0, 3.0, 1.0), inf3)  # PX4: rate limits, no shaping
    assert px4.attitude.command_lpf_hz == math.inf and px4.pid.command_lpf_hz == math.inf
    ap = for_inner_loop(cfg, inf3, (19.2, 19.2, 4.7))  # ArduPilot defaults
    assert ap.attitude.command_lpf_hz == SHAPED_COMMAND_LPF_HZ == ap.pid.command_lpf_hz
    assert ap.attitude.max_accel_rad_s2 == (19.2, 19.2, 4.7)
