"""The plant against PX4 SITL (SIH quad X): the px4_sih_quadx preset's physics (SIH's
model, ``simulator_sih/sih.cpp``), and the PX4 flavour's boot, status messages, telemetry
schedule and clock as measured on the real binary (``../shared/px4-sitl/``, Dec 2026; the
numbers are in ``sitl_plant/autopilot/px4.py`` and ``sitl_plant/mavlink_link.py``).

GIVEN/WHEN/THEN; expected values are worked out in the comments from SIH's equations and
PX4's code, or are the measured values themselves. SIH's defaults: m 1 kg, T_MAX 5 N and
Q_MAX 0.1 N m per rotor at actuator output u = 1, L_ROLL = L_PITCH 0.2 m, I = diag(0.025,
0.025, 0.030) kg m^2, KDV 1 N s/m, KDW 0.025 N m s/rad, T_TAU 0.05 s.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from pathlib import Path

import pytest

from offboard.config.controller import load_controller_config
from offboard.config.world import SensorConfig
from sitl_plant.autopilot import (
    RESULT_ACCEPTED,
    RESULT_TEMPORARILY_REJECTED,
    Mode,
    Px4Startup,
    make_autopilot,
)
from sitl_plant.mavlink_link import LinkConfig, MavlinkServer
from sitl_plant.physics import GRAVITY_M_S2, QuadrotorPlant, VehicleConfigError, load_vehicle
from sitl_plant.physics.vehicle import PRESET_DIR

SIH = load_vehicle("px4_sih_quadx")
CFG = load_controller_config()
T_MAX, Q_MAX, L_ARM, KDV, KDW, TAU = 5.0, 0.1, 0.2, 1.0, 0.025, 0.05
R_MAX = SIH.rotor_speed_max_rad_s


def sih_moments(u):
    """sih.cpp generate_force_and_torques, quadcopter: (T, M_x, M_y, M_z) for outputs u."""
    u0, u1, u2, u3 = u
    return (T_MAX * (u0 + u1 + u2 + u3),
            L_ARM * T_MAX * (-u0 + u1 + u2 - u3),
            L_ARM * T_MAX * (u0 - u1 + u2 - u3),
            Q_MAX * (u0 + u1 - u2 - u3))


def speeds(u):
    """Rotor speeds that give actuator outputs u: the preset's thrust c_t r^2 = T_MAX u."""
    return tuple(R_MAX * math.sqrt(x) for x in u)


# -- the preset ------------------------------------------------------------------------------


def test_preset_is_sihs_quad_x():
    # GIVEN the preset
    p = SIH
    # THEN 4 T_MAX = 20 N of thrust for m g = 9.80665 N: thrust-to-weight 2.0394, linear
    # hover thrust m g / 20 N = 0.49033 (PX4 SITL's measured hover setpoint: 0.4890)
    assert p.mass_kg == 1.0 and p.max_thrust_n == pytest.approx(20.0)
    assert p.thrust_to_weight == pytest.approx(2.0394, abs=1e-4)
    assert p.hover_thrust_linear == pytest.approx(0.49033, abs=1e-5)
    # the roll/pitch lever of every rotor is SIH_L_ROLL = SIH_L_PITCH = 0.2 m, the yaw
    # torque per newton of rotor thrust Q_MAX / T_MAX = 0.02 m
    assert p.arm_moment_m == pytest.approx(0.2, abs=1e-12)
    assert p.torque_ratio_m == pytest.approx(0.02)
    assert p.inertia_kg_m2 == (0.025, 0.025, 0.030)
    assert p.drag_coeff_n_s_m == (1.0, 1.0, 1.0) and p.drag_lift_coeff_n_s2_m2 == 0.0
    assert p.angular_damping_n_m_s_rad == 0.025 and p.motor_time_constant_s == 0.05
    assert (p.motor_model, p.ground_contact, p.thrust_curve_factor) == ("thrust", "sih", 0.0)
    assert p.rotor_speed_min_rad_s == 0.0 and p.rotor_inertia_kg_m2 == 0.0


@pytest.mark.parametrize("u", [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1),
                               (0.3, 0.5, 0.7, 0.2)])
def test_thrust_and_moments_are_sihs_for_each_rotor(u):
    # GIVEN the motors settled at actuator outputs u (rotor speed r_max sqrt(u))
    plant = QuadrotorPlant(SIH, position_m=(0.0, 0.0, -10.0))
    plant.set_state(rotor_speeds_rad_s=speeds(u))
    # THEN thrust and torque are SIH's: e.g. rotor 1 (front right) alone at u = 1: T 5 N,
    # M = (0.2 * 5 * -1, 0.2 * 5 * +1, 0.1 * +1) = (-1, 1, 0.1) N m (rolls left, pitches
    # nose up, yaws right)
    t, mx, my, mz = sih_moments(u)
    assert plant.thrust_n == pytest.approx(t, abs=1e-12)
    assert plant.torque_n_m == pytest.approx((mx, my, mz), abs=1e-12)


def test_the_motor_lag_acts_on_thrust_as_sihs_filter_of_u():
    # GIVEN all four motors stopped, the vehicle far from the ground
    plant = QuadrotorPlant(SIH, position_m=(0.0, 0.0, -100.0))
    plant.set_state(rotor_speeds_rad_s=(0.0,) * 4)
    # WHEN full output is commanded (u 0 -> 1)
    # THEN the thrust follows SIH's u += dt / T_TAU (u_sp - u): T(t) = 20 (1 - e^(-t / 0.05))
    # N: 12.642 N at one time constant, 17.293 N at two; a lag on the rotor speed would
    # give 20 (1 - e^-1)^2 = 7.99 N at the first. thrust_n is the start of the last step,
    # so after n steps it is t = (n - 1) ms.
    for _ in range(51):
        plant.step((R_MAX,) * 4)
    assert plant.thrust_n == pytest.approx(20.0 * (1.0 - math.exp(-1.0)), rel=1e-6)
    for _ in range(50):
        plant.step((R_MAX,) * 4)
    assert plant.thrust_n == pytest.approx(20.0 * (1.0 - math.exp(-2.0)), rel=1e-6)
    # and half the output settles at half the thrust: linear in u (T_MAX u per rotor)
    for _ in range(2000):
        plant.step(speeds((0.5,) * 4))
    assert plant.thrust_n == pytest.approx(10.0, rel=1e-9)
    assert plant.rotor_speeds_rad_s == pytest.approx(speeds((0.5,) * 4), rel=1e-9)


def test_drag_is_minus_kdv_v_in_the_earth_frame_for_any_attitude():
    # GIVEN the vehicle rolled 30 deg, pitched -20 deg, yawed 100 deg, moving at
    # (3, -4, 2) m/s, motors stopped
    q = _euler_q(math.radians(30), math.radians(-20), math.radians(100))
    plant = QuadrotorPlant(SIH, position_m=(0.0, 0.0, -100.0))
    plant.set_state(attitude_q=q, velocity_m_s=(3.0, -4.0, 2.0), rotor_speeds_rad_s=(0.0,) * 4)
    # THEN the drag is SIH's -KDV v = (-3, 4, -2) N (equal k on every body axis is
    # R (-k I) R^T v = -k v) and the acceleration is g e3 + drag / m
    assert plant.drag_force_n == pytest.approx((-3.0, 4.0, -2.0), abs=1e-12)
    assert plant.acceleration_m_s2 == pytest.approx((-3.0, 4.0, GRAVITY_M_S2 - 2.0), abs=1e-12)


def test_angular_damping_and_euler_coupling_are_sihs():
    # GIVEN body rates w = (1, -2, 0.5) rad/s, motors stopped
    plant = QuadrotorPlant(SIH, position_m=(0.0, 0.0, -100.0))
    plant.set_state(body_rates_rad_s=(1.0, -2.0, 0.5), rotor_speeds_rad_s=(0.0,) * 4)
    # THEN w_dot = I^-1 (-KDW w - w x I w) (sih.cpp equations_of_motion):
    # I w = (0.025, -0.05, 0.015); w x I w = (-2 * 0.015 - 0.5 * -0.05, 0.5 * 0.025 - 1 *
    # 0.015, 1 * -0.05 - -2 * 0.025) = (-0.005, -0.0025, 0); -KDW w = (-0.025, 0.05,
    # -0.0125); sum (-0.02, 0.0525, -0.0125) / (0.025, 0.025, 0.03) = (-0.8, 2.1, -0.41667)
    assert plant.angular_acceleration_rad_s2 == pytest.approx((-0.8, 2.1, -0.0125 / 0.03),
                                                               abs=1e-12)


def test_sih_ground_stops_the_fall_in_one_step_and_leaves_the_rotation_free():
    # GIVEN the vehicle 0.5 mm above the ground falling at 1 m/s, rolled 10 deg and
    # rolling at 0.5 rad/s, motors stopped
    phi0 = math.radians(10.0)
    plant = QuadrotorPlant(SIH, position_m=(0.0, 0.0, -0.0005), ground=True)
    plant.set_state(attitude_q=(math.cos(phi0 / 2), math.sin(phi0 / 2), 0.0, 0.0),
                    velocity_m_s=(0.0, 0.0, 1.0), body_rates_rad_s=(0.5, 0.0, 0.0),
                    rotor_speeds_rad_s=(0.0,) * 4)
    # WHEN it reaches the plane
    plant.step((0.0,) * 4)  # ends just below it: z -0.0005 + 0.001 + g/2 1e-6 > 0
    assert plant.position_m[2] > 0.0 and not plant.on_ground
    plant.step((0.0,) * 4)
    # THEN the ground takes it in one step: velocity zero, and the position moved half of
    # the old velocity's step (SIH's trapezoidal integration), then stays
    p_first = plant.position_m
    assert plant.on_ground and plant.velocity_m_s == (0.0, 0.0, 0.0)
    assert 0.0 < p_first[2] < 0.002 and p_first[:2] == pytest.approx((0.0, 0.0), abs=1e-15)
    for _ in range(998):
        plant.step((0.0,) * 4)
    assert plant.position_m == p_first and plant.velocity_m_s == (0.0, 0.0, 0.0)
    # and nothing holds the attitude: the roll rate only decays by KDW / Ixx = 1/s, so
    # after 1 s phi = phi0 + 0.5 (1 - e^-1) = 0.1745 + 0.3161 rad (the friction ground
    # would have levelled it)
    w, x = plant.attitude_q[0], plant.attitude_q[1]
    assert 2.0 * math.atan2(x, w) == pytest.approx(phi0 + 0.5 * (1.0 - math.exp(-1.0)), abs=1e-6)
    assert plant.body_rates_rad_s[0] == pytest.approx(0.5 * math.exp(-1.0), abs=1e-6)
    # the accelerometer of a vehicle held by the ground reads -g along the plumb line
    ax, ay, az = plant.specific_force_body_m_s2
    # (at the start of the last step: 0.18 rad/s x 1 ms earlier, g x 1.8e-4 = 1.8e-3 m/s^2)
    assert ay == pytest.approx(-GRAVITY_M_S2 * math.sin(2.0 * math.atan2(x, w)), abs=3e-3)
    assert ax == pytest.approx(0.0, abs=1e-9)


def test_sih_ground_lets_go_once_the_thrust_exceeds_the_weight():
    # GIVEN the vehicle resting on the ground, motors stopped
    plant = QuadrotorPlant(SIH, ground=True)
    assert plant.on_ground and plant.rotor_speeds_rad_s == (0.0,) * 4
    # WHEN u = 0.6 is commanded: the thrust 12 (1 - e^(-t / 0.05)) N passes the weight
    # 9.80665 N at t = -0.05 ln(1 - 9.80665 / 12) = 0.0847 s
    for _ in range(80):
        plant.step(speeds((0.6,) * 4))
    # THEN it is held until then, and climbs after
    assert plant.on_ground and plant.position_m == (0.0, 0.0, 0.0)
    for _ in range(420):
        plant.step(speeds((0.6,) * 4))
    assert not plant.on_ground and plant.position_m[2] < -0.05


def _euler_q(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# -- presets: the new keys ---------------------------------------------------------------------


def _preset(tmp_path, text_changes: dict[str, str | None]):
    lines = []
    for line in (PRESET_DIR / "px4_sih_quadx.toml").read_text().splitlines():
        key = line.split("=")[0].strip()
        if key in text_changes:
            value = text_changes.pop(key)
            if value is not None:
                lines.append(f"{key} = {value}")
        else:
            lines.append(line)
    path = tmp_path / "sih.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_motor_model_and_ground_contact_default_to_the_papers_and_are_checked(tmp_path):
    # GIVEN the preset without the two keys THEN the paper's model: rotor-speed lag, friction
    p = load_vehicle(_preset(tmp_path, {"motor_model": None, "ground_contact": None}))
    assert (p.motor_model, p.ground_contact) == ("rotor_speed", "friction")
    assert load_vehicle("x390").motor_model == "rotor_speed"
    # GIVEN a value that is none of the choices THEN the file, key and choices are named
    with pytest.raises(VehicleConfigError, match=r"sih.toml: motor_model = 'rpm' is not one "
                                                 r"of 'rotor_speed', 'thrust'"):
        load_vehicle(_preset(tmp_path, {"motor_model": '"rpm"'}))
    with pytest.raises(VehicleConfigError, match="ground_contact = 'soft'"):
        load_vehicle(_preset(tmp_path, {"ground_contact": '"soft"'}))


def test_airframe_parameters_are_applied_by_their_autopilot_only():
    # GIVEN the SIH preset, which keeps PX4's untouched rate gains and MPC_THR_HOVER 0.5
    px4 = make_autopilot("px4", SIH, CFG)
    # THEN PX4 flies mc_rate_control_params.c's defaults, not the x500-scaled gains the
    # plant gives an airframe that carries none (x390: scaled, so different)
    assert [px4.params[k] for k in ("MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D",
                                    "MC_YAWRATE_P", "MC_YAWRATE_I", "MPC_THR_HOVER")] \
        == [0.15, 0.2, 0.003, 0.2, 0.1, 0.5]
    assert make_autopilot("px4", load_vehicle("x390"), CFG).params["MC_ROLLRATE_P"] != 0.15
    # and ArduPilot ignores the PX4 table (its hover is the vehicle's: 0.4903)
    apm = make_autopilot("ardupilot", SIH, CFG)
    assert apm.params["MOT_THST_HOVER"] == pytest.approx(0.4903)


def test_an_airframe_parameter_the_autopilot_lacks_is_an_error_naming_it(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text((PRESET_DIR / "px4_sih_quadx.toml").read_text()
                    + "MC_NO_SUCH_GAIN = 1.0\n")
    with pytest.raises(VehicleConfigError,
                       match=r"autopilot_params.px4.MC_NO_SUCH_GAIN = 1.0 \(unknown name\)"):
        make_autopilot("px4", load_vehicle(path), CFG)
    path.write_text((PRESET_DIR / "px4_sih_quadx.toml").read_text().replace(
        "MPC_THR_HOVER = 0.5", "MPC_THR_HOVER = 0.95"))
    with pytest.raises(VehicleConfigError, match=r"0.95 \(allowed 0.1 .. 0.8\)"):
        make_autopilot("px4", load_vehicle(path), CFG)


# -- the PX4 flavour: boot, status messages ----------------------------------------------------


class _Peer:
    """A link's far end for lockstep tests: records (simulated time, message)."""

    address = ("lockstep", 0)

    def __init__(self, server: MavlinkServer) -> None:
        self.server = server
        self.got: list[tuple[float, object]] = []

    def send(self, msg) -> bool:
        self.got.append((self.server.ap.t_s, msg))
        return True

    def of(self, kind: str) -> list:
        return [m for _, m in self.got if m.get_type() == kind]


def _served(vehicle=SIH, startup: Px4Startup | None = None, clock_skew: float = 0.0,
            sensors: SensorConfig | None = None):
    ap = make_autopilot("px4", vehicle, CFG, sensors=sensors, startup=startup)
    server = MavlinkServer(ap, LinkConfig(None, ()), clock_skew=clock_skew)
    peer = _Peer(server)
    server._on_peer(peer)
    return ap, server, peer


def _run(server: MavlinkServer, seconds: float) -> None:
    for _ in range(round(seconds / 0.001)):
        server.step()


def _first(peer: _Peer, kind: str) -> float:
    return next(t for t, m in peer.got if m.get_type() == kind)


def test_boot_follows_px4_sitls_timeline():
    # GIVEN the measured boot (PX4 SITL, two starts: times on PX4's own clock)
    ap, server, peer = _served(startup=Px4Startup())
    # WHEN it runs 5 s with PX4's default onboard streams
    flags, states = [], []
    for _ in range(5000):
        server.step()
        flags.append((ap.t_s, ap.estimator_flags))
        states.append((ap.t_s, ap.system_status))
    # THEN the messages start as PX4's did: LOCAL_POSITION_NED and HIGHRES_IMU from 0.25 s
    # (EKF2's local position is published long before it is valid), ESTIMATOR_STATUS at
    # 0.34 s, the first HEARTBEAT at 1.2 s (1.16 / 1.24 s measured), ATTITUDE_QUATERNION
    # at 1.6 s (attitude aligned), GLOBAL_POSITION_INT at 2.8 s (2.70 s measured)
    for kind, t in (("LOCAL_POSITION_NED", 0.25), ("HIGHRES_IMU", 0.25), ("HEARTBEAT", 1.2),
                    ("ESTIMATOR_STATUS", 0.34), ("ATTITUDE_QUATERNION", 1.6),
                    ("GLOBAL_POSITION_INT", 2.8)):
        assert t <= _first(peer, kind) < t + 0.03, kind
    # the estimator's flags go 0x480 (constant position, GPS glitch) -> 0xa4 (vertical)
    # at 0.84 s -> 0xe5 (attitude) at 1.64 s (1.6 here) -> 0x3ff (position) at 2.84 s
    # (2.8 here); at rest CONST_POS_MODE (128) stays set
    changes = [(round(t, 3), f) for (t, f), (_, g) in zip(flags[1:], flags, strict=False) if f != g]
    assert flags[0][1] == 0x480
    assert changes == [(0.84, 0xA4), (1.6, 0xE5), (2.8, 0x3FF)]
    # HEARTBEAT: UNINIT (0) until the pre-flight checks pass at 4.2 s (4.17 / 4.27 s
    # measured), STANDBY (3) after; never BOOT
    assert {s for t, s in states if t < 4.2 - 1e-6} == {0}
    assert {s for t, s in states if t >= 4.2} == {3}
    hb = peer.of("HEARTBEAT")
    assert [m.system_status for m in hb] == [0, 0, 0, 3]  # at 1.2, 2.2, 3.2, 4.2 s
    assert all(m.custom_mode == 4 << 16 | 3 << 24 and m.base_mode == 29 for m in hb)


def test_boot_scales_in_shape():
    # GIVEN the boot scaled to a position at 0.5 s (the measured 2.8 s times 0.5 / 2.8)
    st = Px4Startup.scaled(0.5)
    # THEN every event keeps its proportion: heartbeat 1.2 * 0.5 / 2.8 = 0.2143 s, checks
    # pass at 4.2 * 0.5 / 2.8 = 0.75 s
    assert (st.position_s, st.heartbeat_s, st.checks_s) == pytest.approx((0.5, 0.2143, 0.75),
                                                                           abs=1e-4)
    # and the default is that shape with the checks passing at 0.5 s (arming from there)
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(0.49)
    assert ap.arm().result == RESULT_TEMPORARILY_REJECTED
    ap.run_for(0.02)
    assert ap.arm().result == RESULT_ACCEPTED


def _take_off_and_land(ap, server, mode_before: Mode):
    """Booted, in ``mode_before``: arm, take off to 2.5 m, land. Returns (t, flags, status)
    every 10 ms from the arm on, and the time of the disarm."""
    _run(server, 1.0)
    assert ap.set_mode(mode_before).result == RESULT_ACCEPTED
    if mode_before is Mode.OFFBOARD:
        assert ap.set_position_target(0, (0.0, 0.0, -2.5), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert ap.arm().result == RESULT_ACCEPTED
    if mode_before is not Mode.OFFBOARD:
        assert ap.command(22, (0, 0, 0, math.nan, math.nan, math.nan, 2.5)).result == 0
    trace = []
    for k in range(6000):
        if mode_before is Mode.OFFBOARD and k % 20 == 0:
            ap.set_position_target(0, (0.0, 0.0, -2.5), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
        server.step()
        if k % 10 == 0:
            trace.append((ap.t_s, ap.estimator_flags, ap.system_status))
    assert ap.plant.position_m[2] < -2.0
    assert ap.command(21, (0,) * 7).result == RESULT_ACCEPTED  # NAV_LAND
    t_disarm = None
    for k in range(15000):
        server.step()
        if k % 10 == 0:
            trace.append((ap.t_s, ap.estimator_flags, ap.system_status))
        if not ap.armed and t_disarm is None:
            t_disarm = ap.t_s
    assert t_disarm is not None and ap.t_s - t_disarm > 4.0
    return trace, t_disarm


def test_flags_in_flight_and_at_rest_after_a_landing():
    # GIVEN a flight from AUTO.LOITER: take-off, hover, land
    ap, server, peer = _served()
    trace, t_disarm = _take_off_and_land(ap, server, Mode.HOLD)
    # THEN armed the flags lose CONST_POS_MODE: 0x3ff - 128 = 0x37f (measured from the
    # arm on); disarmed they stay 0x37f until EKF2's vehicle_at_rest, 2.2 s after the
    # disarm (measured 2.2 s), then 0x3ff
    armed = [f for t, f, s in trace if t < t_disarm]
    assert set(armed) == {0x37F}
    assert {f for t, f, s in trace if t_disarm <= t < t_disarm + 2.19} == {0x37F}
    assert {f for t, f, s in trace if t >= t_disarm + 2.21} == {0x3FF}
    # HEARTBEAT ACTIVE (4) armed; after the landing's disarm PX4 is back in the last mode
    # asked for that allows arming, AUTO.LOITER, and STANDBY (3) again (measured)
    assert {s for t, f, s in trace if t < t_disarm} == {4}
    assert ap.mode is Mode.HOLD and ap.system_status == 3


def test_after_an_offboard_flight_px4_is_back_in_offboard_and_uninit():
    # GIVEN a flight in OFFBOARD (position targets) ended by the autopilot's LAND
    ap, server, peer = _served()
    _take_off_and_land(ap, server, Mode.OFFBOARD)
    # THEN after the disarm the mode is OFFBOARD again (the user's intention: LAND
    # prevents arming, so _nav_state_after_disarming stays OFFBOARD) and, with no offboard
    # signal, the checks fail: HEARTBEAT UNINIT (0), as measured after a landing
    assert not ap.armed and ap.mode is Mode.OFFBOARD
    assert ap.system_status == 0
    hb = peer.of("HEARTBEAT")[-1]
    assert (hb.system_status, hb.custom_mode, hb.base_mode) == (0, 6 << 16, 1)


def test_heartbeat_base_mode_flags_are_px4s():
    # GIVEN a booted vehicle
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(1.0)
    # THEN base_mode is CUSTOM_MODE (1) plus the mode's control flags (HEARTBEAT.hpp), as
    # measured: AUTO.LOITER 1 + 4 + 8 + 16 = 29, OFFBOARD with no setpoint 1; armed + 128
    assert ap.base_mode == 29
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED and ap.base_mode == 1
    # OFFBOARD with body rates: no attitude control, 1; with a position target: STABILIZE
    # (16): 17, armed 145 (measured with position targets)
    assert ap.set_attitude_target(128, (0.0, 0.0, 0.0), 0.3)
    assert ap.base_mode == 1
    assert ap.set_position_target(0, (0.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert ap.base_mode == 17
    assert ap.arm().result == RESULT_ACCEPTED and ap.base_mode == 145
    # POSCTL: MANUAL_INPUT (64) + STABILIZE: 81, armed 209 (measured in the failsafe)
    assert ap.set_mode(Mode.POSCTL).result == RESULT_ACCEPTED and ap.base_mode == 209


def test_sys_status_bits_are_px4s():
    # GIVEN the measured boot
    ap, server, peer = _served(startup=Px4Startup())
    _run(server, 5.0)
    got = [(round(t, 3), (m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                          m.onboard_control_sensors_health))
           for t, m in peer.got if m.get_type() == "SYS_STATUS"]
    # THEN (present, enabled, health) go as measured: nothing present but healthy bits
    # 0x321c83f before the sensors are up; gyro, accel, mag, baro (0xf), XY position
    # (0x4000), logging and battery (0x3000000) present, RC (0x10000) enabled, from the
    # attitude; GPS (0x20) present and XY position healthy with the position; the pre-arm
    # bit (0x10000000) only ever in health, once PX4 can arm (4.2 s)
    by_phase = {v for t, v in got if t < 1.6}, {v for t, v in got if 1.6 <= t < 2.8}, \
        {v for t, v in got if 2.8 <= t < 4.2}, {v for t, v in got if t >= 4.2}
    assert by_phase == ({(0, 0, 0x321C83F)}, {(0x300400F, 0x301400F, 0x320883F)},
                        {(0x300402F, 0x301402F, 0x320C83F)},
                        {(0x300402F, 0x301402F, 0x1320C83F)})
    assert not any(p & 0x10000000 or e & 0x10000000 for t, (p, e, h) in got)
    # and at 5 Hz (PX4's onboard default; 4.94 Hz measured): first at 0.34 s, every 200 ms
    assert [t for t, v in got][:3] == [0.34, 0.54, 0.74]


def test_run_prearm_checks_is_accepted_without_text():
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(0.1)
    # Commander.cpp: VEHICLE_CMD_RUN_PREARM_CHECKS -> ACCEPTED; its findings go out as
    # events, no STATUSTEXT (measured: none during boot, in OFFBOARD without a signal,
    # after a landing)
    texts = len(ap.status_texts)
    assert ap.command(401, (0,) * 7).result == RESULT_ACCEPTED
    assert len(ap.status_texts) == texts


# -- the PX4 flavour: telemetry schedule and clock ---------------------------------------------


def _ask(server: MavlinkServer, peer: _Peer, msg_id: int, hz: float) -> None:
    link = server.links[peer]
    assert server._command(link, 511, (float(msg_id), 1e6 / hz, 0, 0, 0, 0, 0)) == RESULT_ACCEPTED


def _ticks(peer: _Peer, t0: float, t1: float) -> dict[float, list[str]]:
    out: dict[float, list[str]] = {}
    for t, m in peer.got:
        if t0 <= t < t1:
            out.setdefault(round(t, 3), []).append(m.get_type())
    return out


def test_a_250_hz_request_is_served_as_px4_sitl_serves_it():
    # GIVEN a booted vehicle asked for LOCAL_POSITION_NED, ATTITUDE_QUATERNION and
    # HIGHRES_IMU at 250 Hz (4000 us), ODOMETRY and ATTITUDE at PX4's defaults (30, 100 Hz)
    ap, server, peer = _served()
    _run(server, 1.0)
    for msg_id in (32, 31, 105):
        _ask(server, peer, msg_id, 250.0)
    # WHEN 2 s pass (from 1.5 s on)
    _run(server, 3.5)

    def stamps(kind, usec=False):
        return [(m.time_usec // 1000 if usec else m.time_boot_ms) for t, m in peer.got
                if m.get_type() == kind and 1.5 <= t < 3.5]

    aq, lpn, imu = stamps("ATTITUDE_QUATERNION"), stamps("LOCAL_POSITION_NED"), \
        stamps("HIGHRES_IMU", usec=True)
    odom, att = stamps("ODOMETRY", usec=True), stamps("ATTITUDE")
    # THEN (PX4 SITL's lockstep ticks every 4 ms; EKF2's local position every 8 ms):
    # ATTITUDE_QUATERNION and HIGHRES_IMU every tick, 500 in 2 s, stamps 4 ms apart;
    # LOCAL_POSITION_NED only every other tick, 125 Hz (measured 123.8 Hz delivered, 125 Hz
    # by stamps), 8 ms apart, on the ticks 4 ms past a multiple of 8 (as measured)
    assert len(aq) == len(imu) == 500 and set(_diffs(aq)) == set(_diffs(imu)) == {4}
    assert len(lpn) == 250 and set(_diffs(lpn)) == {8} and {s % 8 for s in lpn} == {4}
    # every LOCAL_POSITION_NED stamp is that tick's ATTITUDE_QUATERNION stamp (4684 of
    # 4713 measured; the others lost with a late tick)
    assert set(lpn) <= set(aq)
    # ODOMETRY at 30 Hz rides the 8 ms topic: MavlinkStream::update sends once more than
    # 33.33 - 0.45 ms have passed and moves its mark on by 33.33 ms, so the gaps are
    # 40, 32, 32, 32, 32, 32 ms (200 ms per 6: 30 Hz; measured 32 / 40 ms, 29.7 Hz)
    assert set(_diffs(odom)) == {32, 40} and len(odom) in (59, 60, 61)
    assert set(odom) <= set(lpn)
    # ATTITUDE at 100 Hz on the 4 ms grid: 12, 8, 12, 8 ms (measured 99.0 Hz)
    assert set(_diffs(att)) == {8, 12} and len(att) in (199, 200, 201)
    # one tick's messages go out in PX4's stream order (measured: HIGHRES_IMU,
    # LOCAL_POSITION_NED, ATTITUDE, ODOMETRY, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT)
    order = ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY",
             "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT")
    for kinds in _ticks(peer, 1.5, 3.5).values():
        sent = [k for k in kinds if k in order]
        assert sent == sorted(sent, key=order.index)


def _diffs(values):
    return [b - a for a, b in zip(values, values[1:], strict=False)]


def test_px4s_default_onboard_streams():
    # GIVEN a booted vehicle on PX4's onboard defaults
    ap, server, peer = _served()
    _run(server, 1.0)
    peer.got.clear()
    # WHEN 10 s pass
    _run(server, 10.0)
    rates = {k: n / 10.0 for k, n in Counter(m.get_type() for _, m in peer.got).items()}
    # THEN the rates are mavlink_main.cpp's for MAVLINK_MODE_ONBOARD, as measured (19 s
    # at rest): ATTITUDE 99.0, HIGHRES_IMU / ATTITUDE_QUATERNION / GLOBAL_POSITION_INT 49.5,
    # LOCAL_POSITION_NED / ODOMETRY 29.7, TIMESYNC / VFR_HUD / ATTITUDE_TARGET (none:
    # disarmed) 9.9, GPS_RAW_INT 7.9 (every GPS sample, 124 / 128 ms), SYS_STATUS /
    # EXTENDED_SYS_STATE 4.9, HEARTBEAT / ESTIMATOR_STATUS / SYSTEM_TIME / GPS_GLOBAL_ORIGIN
    # 1.0, HOME_POSITION / BATTERY_STATUS 0.5 Hz
    expected = {"ATTITUDE": 100, "HIGHRES_IMU": 50, "ATTITUDE_QUATERNION": 50,
                "GLOBAL_POSITION_INT": 50, "LOCAL_POSITION_NED": 30, "ODOMETRY": 30,
                "TIMESYNC": 10, "VFR_HUD": 10, "GPS_RAW_INT": 8.1, "SYS_STATUS": 5,
                "EXTENDED_SYS_STATE": 5, "HEARTBEAT": 1, "ESTIMATOR_STATUS": 1,
                "SYSTEM_TIME": 1, "GPS_GLOBAL_ORIGIN": 1, "HOME_POSITION": 0.5,
                "BATTERY_STATUS": 0.5}
    assert rates == pytest.approx(expected, abs=0.11)


def test_odometry_is_px4s_ekf2_odometry():
    # GIVEN a vehicle climbing in OFFBOARD towards 3 m
    ap, server, peer = _served()
    _run(server, 1.0)
    ap.set_mode(Mode.OFFBOARD)
    for _ in range(40):
        ap.set_position_target(0, (1.0, 0.0, -3.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
        if _ == 0:
            assert ap.arm().result == RESULT_ACCEPTED
        _run(server, 0.05)
    odom = peer.of("ODOMETRY")[-1]
    lpn = next(m for m in reversed(peer.of("LOCAL_POSITION_NED"))
               if m.time_boot_ms == odom.time_usec // 1000)
    # THEN ODOMETRY (streams/ODOMETRY.hpp on vehicle_odometry) has the local position's
    # stamp, its position, and its NED velocity (child_frame_id MAV_FRAME_LOCAL_NED, as
    # measured), estimator type MAV_ESTIMATOR_TYPE_AUTOPILOT (8), quality 0
    assert (odom.frame_id, odom.child_frame_id, odom.estimator_type, odom.quality) == (1, 1, 8, 0)
    assert (odom.x, odom.y, odom.z) == pytest.approx((lpn.x, lpn.y, lpn.z), abs=1e-6)
    assert (odom.vx, odom.vy, odom.vz) == pytest.approx((lpn.vx, lpn.vy, lpn.vz), abs=1e-6)
    assert abs(odom.vz) > 0.1  # moving: a body-frame velocity would differ


def test_attitude_rates_are_the_filtered_gyro_as_px4s_vehicle_angular_velocity():
    # GIVEN a gyro with 0.1 rad/s white noise per 1 ms sample, the vehicle at rest
    ap, server, peer = _served(sensors=SensorConfig(gyro_noise_rad_s=0.1))
    _run(server, 1.0)
    _ask(server, peer, 31, 250.0)
    _ask(server, peer, 105, 250.0)
    peer.got.clear()
    _run(server, 8.0)
    rates = [m.rollspeed for m in peer.of("ATTITUDE_QUATERNION")]
    raw = [m.xgyro for m in peer.of("HIGHRES_IMU")]
    # THEN HIGHRES_IMU carries the raw gyro (std 0.1) and ATTITUDE_QUATERNION the gyro
    # low-passed at IMU_GYRO_CUTOFF 40 Hz (2nd-order Butterworth: noise bandwidth
    # 40 (pi / 4) / sin(pi / 4) = 44.4 Hz of the 500 Hz band, std x sqrt(44.4 / 500) =
    # 0.030)
    assert statistics.pstdev(raw) == pytest.approx(0.1, rel=0.05)
    assert statistics.pstdev(rates) == pytest.approx(0.1 * math.sqrt(44.43 / 500.0), rel=0.1)


def test_clock_skew_stamps_with_a_slower_autopilot_clock():
    # GIVEN the autopilot clock 1.5 % slow (PX4 SITL's measured against the host)
    ap, server, peer = _served(clock_skew=0.015)
    # WHEN 10 s of simulated time pass
    _run(server, 10.0)
    # THEN the stamps are 0.985 x the simulated time: at 50 Hz from the attitude's first
    # tick (0.192 s with the default boot) the last ATTITUDE_QUATERNION goes at 9.992 s
    # and says 9992 x 0.985 = 9842.1 -> 9842 ms, HIGHRES_IMU 9 842 120 us; samples 20 ms
    # of simulation apart are 19.7 ms apart by their stamps; the rate stays 50 Hz of
    # simulated time: (9.992 - 0.192) / 0.02 + 1 = 491 attitudes
    last_t, last = [(t, m) for t, m in peer.got if m.get_type() == "ATTITUDE_QUATERNION"][-1]
    assert last_t == pytest.approx(9.992) and last.time_boot_ms == 9842
    imu = peer.of("HIGHRES_IMU")
    assert imu[-1].time_usec == 9_842_120
    assert imu[-1].time_usec - imu[-2].time_usec == 19_700
    assert len(peer.of("ATTITUDE_QUATERNION")) == 491
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    link = server.links[peer]
    server._timesync(link, mavlink.MAVLink_timesync_message(0, 123))  # at t = 10.000 s
    assert peer.got[-1][1].tc1 == 9_850_000_000 and peer.got[-1][1].ts1 == 123


def test_hover_takes_sihs_thrust_linear_in_the_output():
    # GIVEN the SIH quad hovering in AUTO.LOITER at 2.5 m
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(1.0)
    assert ap.arm().result == RESULT_ACCEPTED
    assert ap.command(22, (0, 0, 0, math.nan, math.nan, math.nan, 2.5)).result == RESULT_ACCEPTED
    ap.run_for(10.0)
    thrust = []
    for _ in range(2000):
        ap.step()
        thrust.append(ap._thrust_u)
    # THEN the collective setpoint that holds it is m g / (4 T_MAX) = 9.80665 / 20 = 0.4903
    # (THR_MDL_FAC 0 and SIH's T_MAX u: the setpoint is the output is the thrust; PX4 SITL
    # measured 0.4890 with SIH's 9.808 m/s^2), although MPC_THR_HOVER says 0.5
    assert statistics.fmean(thrust) == pytest.approx(0.4903, abs=5e-4)
    assert ap.params["MPC_THR_HOVER"] == 0.5


def test_cli_clock_skew_and_px4_boot_options(capsys):
    from sitl_plant.cli import _startup, main

    # the PX4 boot scaled from --ekf-delay-s (the measured 2.8 s: Px4Startup() itself)
    assert _startup(2.8, "px4") == Px4Startup()
    assert _startup(None, "px4") is None  # the default: checks pass at 0.5 s
    # a skew outside -0.5 .. 0.5 is refused with the range named
    assert main(["--clock-skew", "0.7", "--mavlink", "udpin://127.0.0.1:0"]) == 2
    assert "--clock-skew 0.7 is out of range (-0.5 .. 0.5)" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["circle_05g", "circle_1g"])
def test_the_px4_sitl_profiles_give_the_plant_px4_sitls_noise_levels(name):
    # GIVEN a PX4 SITL profile's [sensors] and [vehicle] on the plant, at rest, asked for
    # the three streams at 250 Hz as a companion asks
    from offboard.config.profile import load_profile

    profile = load_profile(Path(__file__).resolve().parents[1] / "mission_profiles"
                           / "px4_sitl" / f"{name}.toml")
    assert profile.vehicle == "px4_sih_quadx"
    ap, server, peer = _served(vehicle=load_vehicle(profile.vehicle), sensors=profile.sensors)
    _run(server, 1.0)
    for msg_id in (32, 31, 105):
        _ask(server, peer, msg_id, 250.0)
    peer.got.clear()
    _run(server, 8.0)

    def d2(values):  # white-noise sigma from second differences: std / sqrt(6)
        return statistics.pstdev([a - 2 * b + c for a, b, c in
                                  zip(values, values[1:], values[2:], strict=False)]) / math.sqrt(6)

    lpn = peer.of("LOCAL_POSITION_NED")
    imu = peer.of("HIGHRES_IMU")
    aq = peer.of("ATTITUDE_QUATERNION")
    # THEN measured as on PX4 SITL (second differences of consecutive samples, the hover's
    # levels: position <= 1.1e-4 m, velocity 3.4e-3 m/s RMS over axes, attitude <= 1.7e-4
    # rad; HIGHRES_IMU per-sample std 0.93 m/s^2 and 0.077 rad/s, RMS over axes), the plant
    # delivers the measured levels
    assert d2([m.x for m in lpn]) == pytest.approx(1e-4, rel=0.1)
    assert d2([m.vy for m in lpn]) == pytest.approx(0.0035, rel=0.1)
    assert d2([2.0 * m.q2 for m in aq]) == pytest.approx(1e-4, rel=0.1)  # roll, small angle
    assert statistics.pstdev([m.yacc for m in imu]) == pytest.approx(0.93, rel=0.1)
    assert statistics.pstdev([m.xgyro for m in imu]) == pytest.approx(0.077, rel=0.1)


def _roll_of(q):
    qw, qx, qy, qz = q
    return math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))


def test_a_10_deg_attitude_step_is_flown_as_on_px4_sitl():
    # GIVEN the SIH quad hovering at 2.5 m, then in OFFBOARD on a level attitude stream
    #       (type_mask 7) at 100 Hz
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(1.0)
    assert ap.arm().result == RESULT_ACCEPTED
    ap.command(22, (0, 0, 0, math.nan, math.nan, math.nan, 2.5))
    ap.run_for(8.0)
    level = (1.0, 0.0, 0.0, 0.0)

    def stream(seconds, q, thrust):
        out = []
        for k in range(round(seconds / 0.001)):
            if k % 10 == 0:
                assert ap.set_attitude_target(7, (0.0, 0.0, 0.0), thrust, q)
            ap.step()
            out.append((ap.t_s, _roll_of(ap.plant.attitude_q)))
        return out

    stream(0.5, level, 0.49)
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    stream(2.0, level, 0.49)
    # WHEN the target steps to 10 deg of roll (thrust 0.49 / cos 10 deg)
    t0 = ap.t_s
    r = math.radians(10.0)
    trace = stream(1.0, (math.cos(r / 2), math.sin(r / 2), 0.0, 0.0), 0.49 / math.cos(r))
    # THEN it is flown as PX4 SITL flew the same step (measured, roll and pitch, onset from
    # ATTITUDE_TARGET's stamp): 10 % at 0.100 / 0.104 s, 63 % at 0.268 / 0.264 s, 90 % at
    # 0.412 / 0.428 s, peak 0.99 (no overshoot): MC_ROLL_P 4.0 on the rate loop, SIH's
    # inertia and 50 ms thrust lag
    def reach(fraction):
        return next(t for t, x in trace if x >= fraction * r) - t0

    assert reach(0.632) == pytest.approx(0.266, abs=0.03)
    assert reach(0.9) == pytest.approx(0.42, abs=0.05)
    assert max(x for _, x in trace) < 1.03 * r


def test_a_roll_rate_step_is_flown_as_on_px4_sitl():
    # GIVEN the SIH quad hovering, then in OFFBOARD on a zero body-rate stream (type_mask
    #       128, thrust 0.49) at 100 Hz
    ap = make_autopilot("px4", SIH, CFG)
    ap.run_for(1.0)
    assert ap.arm().result == RESULT_ACCEPTED
    ap.command(22, (0, 0, 0, math.nan, math.nan, math.nan, 2.5))
    ap.run_for(8.0)

    def stream(seconds, rates):
        out = []
        for k in range(round(seconds / 0.001)):
            if k % 10 == 0:
                assert ap.set_attitude_target(128, rates, 0.49)
            ap.step()
            out.append((ap.t_s, ap.reported_rates_rad_s[0]))
        return out

    stream(0.5, (0.0, 0.0, 0.0))
    assert ap.set_mode(Mode.OFFBOARD).result == RESULT_ACCEPTED
    stream(1.5, (0.0, 0.0, 0.0))
    # WHEN the roll rate asked steps to 1 rad/s
    t0 = ap.t_s
    trace = stream(0.15, (1.0, 0.0, 0.0))
    # THEN the rate PX4 reports (ATTITUDE_QUATERNION, 40 Hz filtered) passes 0.5 rad/s
    # 0.072 s after the step and is near 1 rad/s at 0.15 s, as PX4 SITL (measured in roll
    # and pitch doublets, onset from the setpoint's arrival: 0.072 / 0.072 s, 1.04 rad/s
    # at 0.156 s): PX4's default rate gains on SIH's inertia and thrust lag
    half = next(t for t, w in trace if w >= 0.5) - t0
    assert half == pytest.approx(0.072, abs=0.012)
    assert trace[-1][1] == pytest.approx(1.0, abs=0.12)
