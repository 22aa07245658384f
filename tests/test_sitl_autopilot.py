"""The emulated autopilot in lockstep (no sockets): attitude targets, the echoed targets,
fault injection, the built-in controller's PX4-default gains and disarmed rotors."""

from __future__ import annotations

import math

import pytest

from offboard.config.controller import load_controller_config
from offboard.config.faults import FaultEvent, FaultKind, faults_from_table, parse_fault
from offboard.config.schema import ConfigError
from offboard.control.rotation import q_from_euler, q_to_euler, tilt_angle_rad
from sitl_plant.autopilot import RESULT_ACCEPTED, Autopilot, Mode, make_autopilot
from sitl_plant.autopilot.ardupilot import ARMING_DELAY_S
from sitl_plant.physics import load_vehicle

VEHICLE = load_vehicle("x390")
CFG = load_controller_config()
ZERO = (0.0, 0.0, 0.0)


def _hovering(flavor: str = "px4", alt_m: float = 3.0) -> Autopilot:
    """A vehicle that took off with MAV_CMD_NAV_TAKEOFF and holds ``alt_m`` (t ~ 6 s)."""
    ap = make_autopilot(flavor, VEHICLE, CFG, seed=0)
    ap.run_for(1.0)
    if flavor == "ardupilot":
        assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED  # GUIDED
    assert ap.arm().result == RESULT_ACCEPTED
    assert ap.takeoff(alt_m).result == RESULT_ACCEPTED
    # 1.5 m/s climb, then settle; ArduPilot's motors start 2 s after arming
    ap.run_for(alt_m / 1.5 + 2.5 + (ARMING_DELAY_S if flavor == "ardupilot" else 0.0))
    assert ap.plant.position_m[2] == pytest.approx(-alt_m, abs=0.1)
    return ap


def _roll_deg(ap: Autopilot) -> float:
    return math.degrees(q_to_euler(ap.plant.attitude_q)[0])


def _stream_attitude(ap: Autopilot, duration_s: float, q, thrust: float,
                     type_mask: int = 0b111, hz: float = 50.0) -> list[tuple[float, float]]:
    """SET_ATTITUDE_TARGET with ``q`` at ``hz``; returns (t, true roll in deg) per step."""
    every = int(round(1.0 / hz / 0.001))
    trace = []
    for k in range(int(round(duration_s / 0.001))):
        if k % every == 0:
            assert ap.set_attitude_target(type_mask, ZERO, thrust, q)
        ap.step()
        trace.append((ap.t_s, _roll_deg(ap)))
    return trace


# -- 1. attitude targets ---------------------------------------------------------------------

@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_px4_offboard_attitude_target_roll_10deg_reached_within_half_second_and_held(sign):
    # GIVEN a PX4 vehicle hovering at 3 m, then in OFFBOARD on a level attitude stream
    #       (type_mask 7: rates ignored, attitude and thrust used)
    ap = _hovering("px4")
    hover_u = VEHICLE.hover_thrust_linear
    _stream_attitude(ap, 1.2, ap.measurement.attitude_q, hover_u)  # proof of life > 1 s
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    # WHEN the target is a 10 deg roll (q = [cos 5deg, sin 5deg, 0, 0] = [0.9962, 0.0872,
    #      0, 0]; the sign-flipped -q is the same attitude and must not unwind), thrust
    #      u_h / cos 10deg so that the vertical thrust stays the weight
    q = tuple(sign * c for c in q_from_euler(math.radians(10.0), 0.0, 0.0))
    t0 = ap.t_s
    trace = _stream_attitude(ap, 1.5, q, hover_u / math.cos(math.radians(10.0)))
    # THEN within 0.5 s the roll is 10 +- 1 deg (attitude P 4.0 /s: time constant 0.25 s,
    #      ~0.45 s to 10 % error with the rate loop's lag), and it stays there
    reached = [t for t, r in trace if abs(r - 10.0) < 1.0]
    assert reached and reached[0] - t0 < 0.5
    assert all(abs(r - 10.0) < 1.0 for t, r in trace if t - t0 >= 0.5)
    echo = ap.attitude_target
    assert echo is not None and echo.type_mask == 0b111
    assert echo.q == pytest.approx(q, abs=1e-9) and echo.thrust == pytest.approx(
        hover_u / math.cos(math.radians(10.0)))
    assert ap.position_target is None  # an attitude target, no position target


def test_px4_attitude_target_needs_thrust_and_finite_quaternion():
    # GIVEN PX4 (setpoints are taken, and count as a stream, in any mode)
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    q = (1.0, 0.0, 0.0, 0.0)
    # THEN attitude without thrust (bit 64), NaN or zero q, or no q at all are refused
    assert not ap.set_attitude_target(0b111 | 64, ZERO, 0.5, q)
    assert not ap.set_attitude_target(0b111, ZERO, 0.5, (math.nan, 0.0, 0.0, 0.0))
    assert not ap.set_attitude_target(0b111, ZERO, 0.5, (0.0, 0.0, 0.0, 0.0))
    assert not ap.set_attitude_target(0b111, ZERO, 0.5)
    # a non-unit q is normalized (PX4 takes any non-zero quaternion): 2 * identity
    assert ap.set_attitude_target(0b111, ZERO, 0.5, (2.0, 0.0, 0.0, 0.0))
    assert ap._attitude_sp.attitude_q == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_ardupilot_guided_attitude_target_unit_q_flown_non_unit_refused():
    # GIVEN ArduPilot hovering in GUIDED at 3 m
    ap = _hovering("ardupilot")
    q = q_from_euler(math.radians(10.0), 0.0, 0.0)
    # WHEN a quaternion of length^2 1.01 arrives (|q.q - 1| = 0.01 >= 1e-3)
    long_q = tuple(c * math.sqrt(1.01) for c in q)
    # THEN it is refused with a STATUSTEXT, and no guided target is set
    assert not ap.set_attitude_target(0b111, ZERO, 0.5, long_q)
    assert ap._attitude_sp is None
    assert any("not unit length" in text for _, text in ap.status_texts)
    # WHEN the unit q streams with thrust field 0.5 (climb rate 0: hold altitude)
    z0 = ap.plant.position_m[2]
    t0 = ap.t_s
    trace = _stream_attitude(ap, 1.0, q, 0.5)
    # THEN it rolls to 10 deg within 0.5 s and holds altitude (climb-rate PI)
    assert all(abs(r - 10.0) < 1.0 for t, r in trace if t - t0 >= 0.5)
    assert abs(ap.plant.position_m[2] - z0) < 0.3
    echo = ap.attitude_target
    assert echo is not None and echo.thrust == 0.5 and echo.q == pytest.approx(q)


# -- 1b. PX4's rate loop -------------------------------------------------------------------

def test_px4_rate_gains_are_px4s_defaults_on_px4s_x500():
    # GIVEN a vehicle with PX4's gz x500 numbers: Ixx = Iyy 0.0217, Izz 0.04 kg m^2, rotors at
    #       (+-0.174, +-0.174) m (arm 0.174 sqrt 2), 8.55 N each, moment constant 0.016 m
    import dataclasses

    from sitl_plant.autopilot.px4 import RateController

    x500 = dataclasses.replace(VEHICLE, mass_kg=2.0, inertia_kg_m2=(0.0217, 0.0217, 0.04),
                               arm_length_m=0.174 * math.sqrt(2.0), torque_ratio_m=0.016,
                               thrust_coeff_n_s2_rad2=8.55 / VEHICLE.rotor_speed_max_rad_s**2)
    # THEN the gains are mc_rate_control_params.yaml's defaults
    g = RateController.scaled_defaults(x500)
    assert (g["MC_ROLLRATE_P"], g["MC_ROLLRATE_I"], g["MC_ROLLRATE_D"]) == pytest.approx(
        (0.15, 0.2, 0.003), rel=1e-3)
    assert (g["MC_YAWRATE_P"], g["MC_YAWRATE_I"], g["MC_YAWRATE_D"]) == pytest.approx(
        (0.2, 0.1, 0.0), rel=1e-3)
    # AND PX4's allocator normalization: a unit roll setpoint moves each of the 4 motors by
    #     1/sqrt 2 of 8.55 N at 0.174 m: 4 0.174 8.55 / sqrt 2 = 4.208 N m
    assert RateController(x500).torque_scale[0] == pytest.approx(4.208, abs=1e-3)


def test_px4_rate_loop_follows_a_roll_rate_step_like_a_tuned_px4():
    # GIVEN PX4 hovering in OFFBOARD on body rates (x390: 30 ms motors)
    ap = _hovering("px4")
    hover_u = VEHICLE.hover_thrust_linear
    for _ in range(1200):  # proof of life, then OFFBOARD
        ap.set_attitude_target(128, (0.0, 0.0, 0.0), hover_u)
        ap.step()
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    # WHEN the roll rate setpoint steps to 1 rad/s for 0.3 s
    t0, trace = ap.t_s, []
    for _ in range(300):
        ap.set_attitude_target(128, (1.0, 0.0, 0.0), hover_u)
        ap.step()
        trace.append((ap.t_s - t0, ap.plant.body_rates_rad_s[0]))
    # THEN it reaches 63 % in 35-75 ms (loop gain as PX4's defaults on the x500, 29 /s,
    #      plus the 30 ms motors: about 34 + 30 ms) and overshoots by less than 15 %
    t63 = next(t for t, w in trace if w >= 0.632)
    assert 0.035 <= t63 <= 0.075, t63
    assert max(w for _, w in trace) < 1.15
    assert trace[-1][1] == pytest.approx(1.0, abs=0.1)


# -- 2. echoed targets ------------------------------------------------------------------------

def test_position_target_echo_builtin_hold_offboard_target_and_none_when_disarmed():
    # GIVEN a landed, disarmed vehicle: no targets
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    ap.run_for(1.0)
    assert ap.attitude_target is None and ap.position_target is None
    # WHEN it holds 3 m after takeoff
    ap = _hovering("px4")
    # THEN the built-in controller's reference is echoed: type_mask 0, z = -3 m
    pt = ap.position_target
    assert pt is not None and pt.type_mask == 0
    assert pt.position_m[2] == pytest.approx(-3.0, abs=0.01)
    assert ap.t_s - pt.time_s <= 0.004 + 1e-9  # 250 Hz
    at = ap.attitude_target
    assert at is not None and at.type_mask == 0 and math.isfinite(at.q[0])
    # WHEN offboard position-only targets (type_mask 3576) stream: not echoed before
    #      the switch to OFFBOARD (not applied), echoed as received once in OFFBOARD
    for k in range(1200):
        if k % 50 == 0:
            assert ap.set_position_target(3576, (1.0, 2.0, -3.0), ZERO, ZERO, 0.0, 0.0)
        ap.step()
    assert ap.position_target.type_mask == 0
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    assert ap.set_position_target(3576, (1.0, 2.0, -3.0), ZERO, ZERO, 0.0, 0.0)
    pt = ap.position_target
    # THEN it is echoed as received, ignored fields NaN
    assert pt.type_mask == 3576 and pt.position_m == (1.0, 2.0, -3.0)
    assert all(math.isnan(v) for v in (*pt.velocity_m_s, *pt.acceleration_m_s2, pt.yaw_rad))


# -- 3. faults: parsing -----------------------------------------------------------------------

def test_parse_fault_cli_forms():
    # GIVEN the four CLI forms  THEN each gives its event
    assert parse_fault("motor:2:0.5@10+5") == FaultEvent(
        FaultKind.MOTOR, 10.0, 5.0, motor=2, efficiency=0.5)
    assert parse_fault("dropout@12+0.5") == FaultEvent(FaultKind.TELEMETRY_DROPOUT, 12.0, 0.5)
    assert parse_fault("spike:velocity:1.5@8+0.1") == FaultEvent(
        FaultKind.SENSOR_SPIKE, 8.0, 0.1, sensor="velocity", vector=(1.5, 1.5, 1.5))
    assert parse_fault("spike:gyro:0.5,0,0@8+0.1").vector == (0.5, 0.0, 0.0)
    assert parse_fault("gust:3,0,0@5+2") == FaultEvent(FaultKind.GUST, 5.0, 2.0,
                                                        vector=(3.0, 0.0, 0.0))
    assert parse_fault("motor:4:0@1+1").end_s == 2.0


@pytest.mark.parametrize("spec", [
    "motor:5:0.5@10+5",  # motor out of 1..4
    "motor:2:1.5@10+5",  # efficiency > 1
    "motor:2@10+5",  # missing efficiency
    "motor:2:0.5@10",  # no duration
    "motor:2:0.5",  # no timing
    "dropout@-1+1",  # negative start
    "dropout@1+0",  # zero duration
    "dropout@1+nan",
    "spike:accel:1@1+1",  # no such sensor
    "spike:velocity:1,2@1+1",  # 2 numbers
    "gust:3,0@5+2",  # 2 numbers
    "smoke@1+1",  # unknown kind
])
def test_parse_fault_rejects_bad_specs_naming_spec_and_forms(spec):
    with pytest.raises(ValueError, match="allowed:") as err:
        parse_fault(spec)
    assert repr(spec) in str(err.value) and "motor:1..4:EFFICIENCY" in str(err.value)


def test_faults_from_table_profile_array_and_errors():
    # GIVEN a profile's [[faults]] array with all four kinds
    tables = [
        {"kind": "motor", "start_s": 10, "duration_s": 5, "motor": 2, "efficiency": 0.5},
        {"kind": "telemetry_dropout", "start_s": 12.0, "duration_s": 0.5},
        {"kind": "sensor_spike", "start_s": 8.0, "duration_s": 0.1, "sensor": "gyro",
         "size": [0.5, 0.0, 0.0]},
        {"kind": "gust", "start_s": 5.0, "duration_s": 2.0, "peak_m_s": [3, 0, 0]},
    ]
    events = faults_from_table(tables, "p.toml")
    assert events == (parse_fault("motor:2:0.5@10+5"), parse_fault("dropout@12+0.5"),
                      parse_fault("spike:gyro:0.5,0,0@8+0.1"), parse_fault("gust:3,0,0@5+2"))
    # THEN errors name the file, the key and the allowed range
    bad = [dict(tables[0], efficiency=1.5)]
    with pytest.raises(ConfigError, match=r"p\.toml: faults\[0\]\.efficiency = 1\.5 is out "
                                          r"of range \(0 \.\. 1\)") as err:
        faults_from_table(bad, "p.toml")
    assert err.value.key == "faults[0].efficiency"
    with pytest.raises(ConfigError, match=r"faults\[1\]\.kind = 'smoke' is not one of"):
        faults_from_table([tables[1], {"kind": "smoke", "start_s": 1, "duration_s": 1}], "p")
    with pytest.raises(ConfigError, match=r"p\.toml: missing required key 'faults\[0\]\.kind'"):
        faults_from_table([{"start_s": 1, "duration_s": 1}], "p.toml")
    with pytest.raises(ConfigError, match="unknown key"):
        faults_from_table([dict(tables[1], motor=2)], "p.toml")  # motor key on a dropout
    with pytest.raises(ConfigError, match=r"faults\[0\]\.peak_m_s must be a list of 3"):
        faults_from_table([dict(tables[3], peak_m_s=[1, 2])], "p.toml")
    with pytest.raises(ConfigError, match="array of tables"):
        faults_from_table({"kind": "gust"}, "p.toml")


# -- 3. faults: physical effects ----------------------------------------------------------------

def test_telemetry_dropout_flag_exactly_for_window_and_logged():
    # GIVEN a dropout from 1.2 s for 0.5 s
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    ap.schedule_fault(parse_fault("dropout@1.2+0.5"))
    flags = []
    for _ in range(2000):
        ap.step()
        flags.append((round(ap.t_s, 3), ap.telemetry_suppressed))
    # THEN the flag is True for t in [1.200, 1.700) s: exactly 500 steps of 1 ms
    on = [t for t, f in flags if f]
    assert on[0] == 1.2 and on[-1] == 1.699 and len(on) == 500
    assert [(e.phase, round(e.time_s, 3)) for e in ap.fault_log] == [
        ("start", 1.2), ("end", 1.7)]
    texts = [text for _, text in ap.status_texts]
    assert "Fault start: telemetry dropout" in texts
    assert "Fault end: telemetry dropout" in texts


def test_failed_motor_4_while_hovering_yaws_and_loses_altitude():
    # GIVEN a hover at 3 m  WHEN motor 4 (rear-right, CW) fails (efficiency 0) at 6.5 s
    ap = _hovering("px4")
    ap.schedule_fault(parse_fault("motor:4:0@6.5+10"))
    ap.run_for(6.5 - ap.t_s)
    assert ap.plant.motor_efficiency == (1.0, 1.0, 1.0, 0.0)
    z0 = ap.plant.position_m[2]
    max_yaw_rate = 0.0
    for _ in range(50):
        ap.run_for(0.01)
        max_yaw_rate = max(max_yaw_rate, abs(ap.plant.body_rates_rad_s[2]))
    # THEN within 0.5 s: a quad cannot balance three rotors' yaw torque (two CCW, one CW
    #      left) and thrust: it spins up in yaw (> 1 rad/s) and drops more than 0.5 m
    assert max_yaw_rate > 1.0
    assert ap.plant.position_m[2] - z0 > 0.5
    assert ap.fault_log[0].text == "Fault start: motor 4 at 0%"


def test_weakened_motor_70_percent_flown_out_by_px4s_rate_loop():
    # GIVEN a hover at 3 m  WHEN motor 2 drops to 70 % for 3 s
    ap = _hovering("px4")
    ap.schedule_fault(parse_fault("motor:2:0.7@6.5+3"))
    ap.run_for(6.5 - ap.t_s)
    max_tilt = 0.0
    max_dz = 0.0
    for _ in range(300):
        ap.run_for(0.01)
        max_tilt = max(max_tilt, math.degrees(tilt_angle_rad(ap.plant.attitude_q)))
        max_dz = max(max_dz, abs(ap.plant.position_m[2] + 3.0))
    # THEN PX4's rate PID integrates the lost torque away: tilt stays < 10 deg (seen:
    #      8.2 deg with PX4 SITL's MC_ROLL_P 4.0, 6.3 with the 6.5 of older releases) and
    #      altitude within 0.3 m (seen: 0.15 m); the rates settle
    assert max_tilt < 10.0 and max_dz < 0.3
    assert max(abs(w) for w in ap.plant.body_rates_rad_s) < 0.2
    # and after the end (9.5 s) the motor is nominal again; the integrator that held the
    # weak motor unwinds (a kick of ~0.4 m) and the hold is back within 0.2 m in 4 s
    ap.run_for(4.0)
    assert ap.plant.motor_efficiency == (1.0, 1.0, 1.0, 1.0)
    assert math.dist(ap.plant.position_m, (0.0, 0.0, -3.0)) < 0.2
    assert [e.phase for e in ap.fault_log] == ["start", "end"]


def test_velocity_spike_seen_by_controller_and_telemetry_not_truth():
    # GIVEN a hover  WHEN a 1.5 m/s velocity spike on each axis lasts 0.1 s from 6.5 s
    ap = _hovering("px4")
    ap.schedule_fault(parse_fault("spike:velocity:1.5@6.5+0.1"))
    ap.run_for(6.55 - ap.t_s)
    meas, truth = ap.measurement.velocity_m_s, ap.plant.velocity_m_s
    # THEN the measurement (what the controllers and telemetry use) is truth + 1.5
    #      within the noise (sigma 0.05 m/s; the truth is ~0.1 m/s, by then reacting)
    assert all(m - t == pytest.approx(1.5, abs=0.25) for m, t in zip(meas, truth, strict=True))
    assert ap.measurement.outlier
    # and the controller reacts to the believed 1.5 m/s descent by climbing (vz < 0)
    assert truth[2] < -0.05
    # WHEN it ends  THEN the measurement is back to the truth and the hold recovers
    ap.run_for(0.1)
    assert all(abs(m - t) < 0.25 for m, t in zip(ap.measurement.velocity_m_s,
                                                  ap.plant.velocity_m_s, strict=True))
    # (PX4's position loop: MPC_XY_P 0.95 /s, a time constant of about 1 s; the kick
    # peaks near 0.23 m: measured) back within 5 cm four time constants later
    ap.run_for(4.0)
    assert math.dist(ap.plant.position_m, (0.0, 0.0, -3.0)) < 0.05


def test_gust_1_minus_cos_added_to_wind_and_flown_out():
    # GIVEN a hover  WHEN a gust of peak 3 m/s north lasts 2 s from 6.5 s
    ap = _hovering("px4")
    ap.schedule_fault(parse_fault("gust:3,0,0@6.5+2"))
    ap.run_for(7.5 - ap.t_s)
    # THEN halfway (7.5 s) the wind is the peak: 3 (1 - cos pi) / 2 = 3 m/s north
    assert ap.plant.wind_m_s == pytest.approx((3.0, 0.0, 0.0), abs=0.01)
    max_north = 0.0
    for _ in range(100):
        ap.run_for(0.01)
        max_north = max(max_north, ap.plant.position_m[0])
    # the drag pushes it downwind (seen: 0.18 m) and the position loop brings it back
    assert 0.05 < max_north < 0.5
    ap.run_for(3.0)
    assert ap.plant.wind_m_s == (0.0, 0.0, 0.0)
    assert abs(ap.plant.position_m[0]) < 0.1
    assert [e.phase for e in ap.fault_log] == ["start", "end"]


# -- 4. built-in controller gains ----------------------------------------------------------------

def test_builtin_controller_uses_px4_default_gains_and_tilt_parameter():
    # GIVEN either flavour  THEN the built-in controller flies PX4's defaults
    #       (mc_pos_control_params.c), not the companion's [pid]
    px4 = make_autopilot("px4", VEHICLE, CFG, seed=0)
    g = px4._pos_ctrl.g
    assert g.pos_p == (0.95, 0.95, 1.0) and g.vel_p == (1.8, 1.8, 4.0)
    assert g.vel_i == (0.4, 0.4, 2.0) and g.vel_d == (0.2, 0.2, 0.0)
    assert g.vel_max_xy_m_s == 12.0
    assert (g.thr_min, g.thr_max, g.thr_xy_margin) == (0.12, 1.0, 0.3)
    assert px4._pos_ctrl.tilt_max == pytest.approx(math.radians(45.0))  # MPC_TILTMAX_AIR
    assert px4.cfg is CFG  # kept for callers, decides nothing
    apm = make_autopilot("ardupilot", VEHICLE, CFG, seed=0)
    assert apm._pos_ctrl.tilt_max == pytest.approx(math.radians(30.0))  # ANGLE_MAX 3000
    assert px4.set_param("MPC_TILTMAX_AIR", 35.0)
    assert px4._pos_ctrl.tilt_max == pytest.approx(math.radians(35.0))


def test_rtl_from_6m_north_returns_lands_and_disarms_with_default_gains():
    # GIVEN PX4 hovering at 3 m, flown 6 m north by offboard position targets
    ap = _hovering("px4")
    target = (6.0, 0.0, -3.0)
    for k in range(7000):
        if k % 50 == 0:
            assert ap.set_position_target(3576, target, ZERO, ZERO, 0.0, 0.0)
        if k == 1200:
            assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
        ap.step()
    assert math.dist(ap.plant.position_m, target) < 0.3
    # WHEN RTL is commanded (MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert ap.command(20, (0.0,) * 7).result == RESULT_ACCEPTED
    # THEN at <= MPC_XY_VEL_MAX it flies home (P 0.95: 5.7 m/s at first), descends at
    #      0.7 m/s (3 m: ~4.3 s) and disarms 2 s after touchdown
    max_speed = 0.0
    for _ in range(160):
        ap.run_for(0.1)
        max_speed = max(max_speed, math.hypot(*ap.plant.velocity_m_s[:2]))
    assert 1.0 < max_speed <= 12.0
    assert not ap.armed and ap.plant.on_ground
    assert math.hypot(*ap.plant.position_m[:2]) < 0.5


# -- 5. disarmed rotors --------------------------------------------------------------------------

def test_disarmed_rotors_spin_down_and_stop_idle_when_armed():
    # GIVEN a landed vehicle: disarmed, the rotors make no thrust
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    ap.run_for(1.0)
    assert ap.plant.motor_efficiency == (0.0, 0.0, 0.0, 0.0) and ap.plant.thrust_n == 0.0
    # WHEN armed on the ground: idle (150 rad/s: 4 c_t r^2 = 4 * 5.3e-6 * 150^2 = 0.48 N)
    assert ap.arm().result == RESULT_ACCEPTED
    ap.run_for(0.1)
    assert ap.plant.thrust_n == pytest.approx(4 * 5.3e-6 * 150.0**2, rel=0.02)
    # WHEN hovering and force-disarmed (param2 21196)
    ap = _hovering("px4")
    hover_n = ap.plant.thrust_n
    assert ap.command(400, (0.0, 21196.0, 0, 0, 0, 0, 0)).result == RESULT_ACCEPTED
    ap.run_for(0.03)
    # THEN the motor model spins down (tau_m 0.03 s: after one tau the speed excess is
    #      e^-1 = 37 %), and once at the idle clamp (~0.2 s) the rotors are stopped
    assert 0.0 < ap.plant.thrust_n < 0.6 * hover_n
    ap.run_for(0.3)
    assert ap.plant.thrust_n == 0.0 and ap.plant.velocity_m_s[2] > 2.0  # falling


def test_motor_fault_scheduled_while_disarmed_applies_once_armed():
    # GIVEN motor 3 at 50 % from t = 0 on a landed, disarmed vehicle
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    ap.schedule_fault(parse_fault("motor:3:0.5@0+100"))
    ap.run_for(1.0)
    # THEN disarmed the rotors stay stopped; armed, motor 3 runs at 50 %
    assert ap.plant.motor_efficiency == (0.0, 0.0, 0.0, 0.0)
    assert ap.arm().result == RESULT_ACCEPTED
    assert ap.plant.motor_efficiency == (1.0, 1.0, 0.5, 1.0)
    assert ap.active_faults == (parse_fault("motor:3:0.5@0+100"),)
