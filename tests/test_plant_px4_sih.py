"""The plant against PX4 SITL (SIH quad X): the px4_sih_quadx preset's physics (SIH's
model, ``simulator_sih/sih.cpp``).

GIVEN/WHEN/THEN; expected values are worked out in the comments from SIH's equations and
PX4's code, or are the measured values themselves. SIH's defaults: m 1 kg, T_MAX 5 N and
Q_MAX 0.1 N m per rotor at actuator output u = 1, L_ROLL = L_PITCH 0.2 m, I = diag(0.025,
0.025, 0.030) kg m^2, KDV 1 N s/m, KDW 0.025 N m s/rad, T_TAU 0.05 s.
"""

from __future__ import annotations

import math

import pytest

from sitl_plant.physics import GRAVITY_M_S2, QuadrotorPlant, VehicleConfigError, load_vehicle
from sitl_plant.physics.vehicle import PRESET_DIR

SIH = load_vehicle("px4_sih_quadx")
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
