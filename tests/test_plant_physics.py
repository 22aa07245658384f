"""Plant physics (sitl_plant.physics): eqs (1)-(8) of the paper, wind, sensors, presets.

GIVEN/WHEN/THEN; expected values are worked out in the comments. The x390 preset:
m = 1.2 kg, J = diag(0.0070, 0.0075, 0.0135) kg m^2, l = 0.195 m, c_t = 5.3e-6 N s^2,
c_r = 0.016 m, J_r = 2e-5 kg m^2, tau_m = 0.03 s, r in [150, 1400] rad/s,
k = (0.25, 0.25, 0.35) N s/m, k_h = 0.002 N s^2/m^2.
"""

from __future__ import annotations

import dataclasses
import math
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_plant.physics import (
    GRAVITY_M_S2,
    PRESET_DIR,
    GustEvent,
    QuadrotorPlant,
    SensorConfig,
    Sensors,
    VehicleConfigError,
    WindConfig,
    WindField,
    load_vehicle,
)

G = GRAVITY_M_S2
X390 = load_vehicle("x390")
# The same airframe without drag or rotational damping, for the conservation tests.
NO_DRAG = dataclasses.replace(
    X390,
    drag_coeff_n_s_m=(0.0, 0.0, 0.0),
    drag_lift_coeff_n_s2_m2=0.0,
    angular_damping_n_m_s_rad=0.0,
)
HOVER = X390.hover_rotor_speed_rad_s


def run(plant: QuadrotorPlant, cmd: tuple[float, ...], seconds: float) -> None:
    for _ in range(round(seconds / plant.dt_s)):
        plant.step(cmd)


def close3(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def rotate(q, v):
    """R(q) v, body -> NED, written independently of the plant (matrix form)."""
    w, x, y, z = q
    r = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return tuple(sum(r[i][j] * v[j] for j in range(3)) for i in range(3))


# -- vehicle preset ---------------------------------------------------------------------


def test_x390_preset_can_fly_the_paper_trajectory_and_has_realistic_drag():
    # GIVEN the bundled preset
    p = X390
    # THEN 4 c_t r_max^2 = 4 * 5.3e-6 * 1400^2 = 41.55 N; weight 1.2 * 9.80665 = 11.77 N
    assert p.max_thrust_n == pytest.approx(41.552)
    assert p.thrust_to_weight == pytest.approx(3.531, abs=1e-3)
    # 2 g horizontal + gravity needs sqrt(1 + 2^2) = 2.24 g of thrust: T/W >= 3 leaves margin
    assert p.thrust_to_weight >= 3.0
    # hover r = sqrt(m g / (4 c_t)) = sqrt(11.768 / 2.12e-5) = 745.0 rad/s
    assert p.hover_rotor_speed_rad_s == pytest.approx(745.05, abs=0.01)
    # drag at 15 m/s: k_x * 15 = 3.75 N = 0.32 g, within the 0.2-0.4 g of this class
    assert 0.2 < p.drag_coeff_n_s_m[0] * 15.0 / p.weight_n < 0.4
    # linear hover thrust (the autopilots' units) h = 11.768 / 41.552 = 0.2832; the motor's
    # true curve f = 0.65 gives f a^2 + (1 - f) a at actuator a: 0.65 + 0.35 = 1 at a = 1,
    # and at a = 0.4436 0.65 * 0.1968 + 0.35 * 0.4436 = 0.2832 (the hover actuator)
    assert p.hover_thrust_linear == pytest.approx(0.2832, abs=1e-4)
    assert p.thrust_fraction(1.0) == pytest.approx(1.0)
    assert p.thrust_fraction(0.4436) == pytest.approx(0.2832, abs=1e-4)


def test_g1_matches_eq_7_with_px4_quad_x_numbering():
    a = 0.195 * math.sqrt(2) / 2
    expected = ((1, 1, 1, 1), (-a, a, a, -a), (a, -a, a, -a), (0.016, 0.016, -0.016, -0.016))
    for row, expected_row in zip(X390.g1, expected, strict=True):
        assert row == pytest.approx(expected_row)


def write_preset(tmp_path, **changes):
    """x390.toml in tmp_path with keys replaced (None removes a key)."""
    lines = []
    for line in (PRESET_DIR / "x390.toml").read_text().splitlines():
        key = line.split("=")[0].strip()
        if key in changes:
            value = changes.pop(key)
            if value is not None:
                lines.append(f"{key} = {value}")
        else:
            lines.append(line)
    lines.extend(f"{key} = {value}" for key, value in changes.items())
    path = tmp_path / "x390.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_load_vehicle_from_a_path_equals_the_bundled_preset(tmp_path):
    assert load_vehicle(write_preset(tmp_path)) == X390


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"mass_kg": -1}, "x390.toml: mass_kg = -1 is out of range (0.05 .. 50 kg)"),
        ({"mass_kg": '"heavy"'}, "x390.toml: mass_kg = 'heavy' must be a number"),
        ({"mass_kg": "true"}, "x390.toml: mass_kg = True must be a number"),
        ({"mass_kg": None}, "x390.toml: missing key 'mass_kg'"),
        ({"wingspan_m": 1.0}, "x390.toml: unknown key 'wingspan_m'"),
        ({"drag_coeff_n_s_m": "[0.1, 0.2]"}, "drag_coeff_n_s_m = [0.1, 0.2] must be a list of 3"),
        (
            {"drag_coeff_n_s_m": "[0.1, -0.2, 0.3]"},
            "x390.toml: drag_coeff_n_s_m = [0.1, -0.2, 0.3] is out of range (0 .. 10 N s/m)",
        ),
        ({"thrust_curve_factor": 1.5}, "thrust_curve_factor = 1.5 is out of range (0 .. 1)"),
        ({"inertia_kg_m2": "[0.001, 0.001, 0.01]"}, "triangle inequality"),
        ({"rotor_speed_min_rad_s": 1500.0}, "must be below rotor_speed_max_rad_s"),
        ({"thrust_coeff_n_s2_rad2": 1e-6}, "cannot lift the weight"),
    ],
)
def test_invalid_preset_names_file_key_and_range(tmp_path, changes, message):
    # GIVEN a preset with one bad key WHEN it is loaded THEN the error says what and where
    with pytest.raises(VehicleConfigError) as error:
        load_vehicle(write_preset(tmp_path, **changes))
    assert message in str(error.value)


def test_params_built_in_code_are_validated_too():
    with pytest.raises(VehicleConfigError, match=r"VehicleParams: motor_time_constant_s = 0 "):
        dataclasses.replace(X390, motor_time_constant_s=0.0, source="VehicleParams")


def test_unknown_preset_name_lists_the_known_ones():
    with pytest.raises(VehicleConfigError, match=r"unknown vehicle preset 'x999' \(known: .*x390"):
        load_vehicle("x999")


# -- rigid body and rotors --------------------------------------------------------------


def test_hover_is_an_equilibrium():
    # GIVEN a level vehicle at the hover rotor speed, no wind (drag is zero at v = 0)
    plant = QuadrotorPlant(X390, position_m=(1.0, 2.0, -10.0), yaw_rad=0.3)
    q0 = plant.attitude_q
    # WHEN it is commanded at the hover speed for 2 s
    run(plant, (HOVER,) * 4, 2.0)
    # THEN 4 c_t r^2 = m g: the position drifts < 1e-6 m and the attitude does not move
    assert plant.t_s == pytest.approx(2.0)
    assert close3(plant.position_m, (1.0, 2.0, -10.0), 1e-6)
    assert close3(plant.attitude_q, q0, 1e-12)
    # an ideal accelerometer reads the thrust: -f/m e3 = -g e3 in body axes
    assert close3(plant.specific_force_body_m_s2, (0.0, 0.0, -G), 1e-9)
    assert plant.thrust_n == pytest.approx(X390.weight_n)


def test_free_fall_follows_half_g_t_squared():
    # GIVEN a vehicle whose motors have all failed (efficiency 0), no drag
    plant = QuadrotorPlant(NO_DRAG, position_m=(0.0, 0.0, -100.0))
    plant.motor_efficiency = (0.0, 0.0, 0.0, 0.0)
    # WHEN it falls for 1.5 s
    run(plant, (HOVER,) * 4, 1.5)
    # THEN z = -100 + g t^2 / 2 = -100 + 11.0325 m, v_z = g t = 14.710 m/s (RK4 is exact
    # for this polynomial), and the accelerometer reads zero (free fall)
    assert plant.position_m[2] == pytest.approx(-100.0 + 0.5 * G * 1.5**2, abs=1e-9)
    assert plant.velocity_m_s[2] == pytest.approx(G * 1.5, abs=1e-9)
    assert plant.acceleration_m_s2 == pytest.approx((0.0, 0.0, G))
    assert close3(plant.specific_force_body_m_s2, (0.0, 0.0, 0.0), 1e-12)
    assert plant.thrust_n == 0.0


def test_level_vehicle_in_constant_wind_is_carried_to_the_wind_speed():
    # GIVEN a level hovering vehicle in a steady 5 m/s wind from the south (blowing north)
    wind = WindField(WindConfig(mean_m_s=(5.0, 0.0, 0.0)), seed=0)
    plant = QuadrotorPlant(X390, wind=wind)
    # WHEN it holds hover thrust and a level attitude (no torques: equal rotor speeds)
    run(plant, (HOVER,) * 4, 4.8)
    # THEN m dv_x/dt = -k_x (v_x - 5), so v_x = 5 (1 - exp(-t k_x / m)); time constant
    # m / k_x = 1.2 / 0.25 = 4.8 s: v_x(4.8 s) = 5 (1 - e^-1) = 3.1606 m/s
    assert plant.velocity_m_s[0] == pytest.approx(5.0 * (1.0 - math.exp(-1.0)), abs=1e-6)
    assert plant.wind_m_s == (5.0, 0.0, 0.0)
    # the drag pushes north: -k_x (v_x - 5) = 0.25 * (5 - 3.16) = 0.46 N
    assert plant.drag_force_n[0] == pytest.approx(0.25 * (5.0 - 3.1606), abs=1e-3)
    # WHEN it keeps drifting for 10 time constants THEN it moves with the air
    run(plant, (HOVER,) * 4, 43.2)
    assert plant.velocity_m_s[0] == pytest.approx(5.0, abs=5e-4)


def test_drag_eq_5_in_body_axes_for_a_yawed_vehicle():
    # GIVEN different k_x, k_y and a vehicle yawed +90 deg (nose east, right side south)
    params = dataclasses.replace(X390, drag_coeff_n_s_m=(0.2, 0.4, 0.35))
    plant = QuadrotorPlant(params, yaw_rad=math.pi / 2)
    # WHEN it flies north at 15 m/s
    plant.set_state(velocity_m_s=(15.0, 0.0, 0.0))
    # THEN v_B = R^T v = (0, -15, 0): d_B = (0, 0.4 * 15, k_h * 15^2) = (0, 6, 0.45) N,
    # d_NED = R d_B = 6 * (body y = south = (-1, 0, 0)) + 0.45 * down = (-6, 0, 0.45) N
    assert close3(plant.drag_force_n, (-6.0, 0.0, 0.45), 1e-9)
    # and d_f of (1) is exactly the drag in flight
    assert close3(plant.external_force_n, plant.drag_force_n, 1e-9)


def test_x390_drag_at_15_m_s_is_a_third_of_a_g():
    plant = QuadrotorPlant(X390)
    plant.set_state(velocity_m_s=(15.0, 0.0, 0.0))
    # k_x * 15 = 3.75 N backwards; k_h * 15^2 = 0.45 N along +z_B (as eq (5) is written)
    assert close3(plant.drag_force_n, (-3.75, 0.0, 0.45), 1e-9)


def test_motor_reaches_63_percent_of_a_step_in_one_time_constant():
    # GIVEN rotors at 500 rad/s
    plant = QuadrotorPlant(X390)
    plant.set_state(rotor_speeds_rad_s=(500.0,) * 4)
    # WHEN commanded to 1000 rad/s for tau_m = 30 ms
    run(plant, (1000.0,) * 4, 0.030)
    # THEN r = 500 + 500 (1 - e^-1) = 816.06 rad/s
    expected = 500.0 + 500.0 * (1.0 - math.exp(-1.0))
    assert plant.rotor_speeds_rad_s == pytest.approx((expected,) * 4, abs=1e-4)


def test_torque_free_rotation_conserves_angular_momentum_and_energy():
    # GIVEN no rotor effect, no damping and a tumbling body about all three axes
    plant = QuadrotorPlant(NO_DRAG)
    plant.motor_efficiency = (0.0, 0.0, 0.0, 0.0)
    omega0 = (3.0, -2.0, 5.0)
    plant.set_state(attitude_q=(0.9, 0.1, -0.3, 0.2), body_rates_rad_s=omega0)
    j = NO_DRAG.inertia_kg_m2

    def momentum_world():
        h_body = tuple(ji * wi for ji, wi in zip(j, plant.body_rates_rad_s, strict=True))
        return rotate(plant.attitude_q, h_body)

    def energy():
        return 0.5 * sum(ji * wi * wi for ji, wi in zip(j, plant.body_rates_rad_s, strict=True))

    h0, e0 = momentum_world(), energy()
    # WHEN it rotates for 2 s (J_xx != J_yy != J_zz: the rates change, w x Jw != 0)
    run(plant, (0.0,) * 4, 2.0)
    # THEN the NED angular momentum R J w (so also |J w|) and 1/2 w.Jw are constant
    assert not close3(plant.body_rates_rad_s, omega0, 0.1)
    assert close3(momentum_world(), h0, 1e-7 * math.dist(h0, (0, 0, 0)))
    assert energy() == pytest.approx(e0, rel=1e-7)


def test_left_rotors_faster_rolls_right():
    # GIVEN hover; WHEN motors 2 (rear-left) and 3 (front-left) speed up, 1 and 4 slow down
    plant = QuadrotorPlant(X390)
    run(plant, (HOVER - 20, HOVER + 20, HOVER + 20, HOVER - 20), 0.05)
    # THEN roll row [-a, a, a, -a]: tau_phi > 0, right wing down, p > 0; no pitch or yaw
    p, q, r = plant.body_rates_rad_s
    assert plant.torque_n_m[0] > 0.0
    assert p > 0.1
    assert abs(q) < 1e-9
    assert abs(r) < 1e-9


def test_front_rotors_faster_pitches_nose_up():
    # GIVEN hover; WHEN motors 1 (front-right) and 3 (front-left) speed up
    plant = QuadrotorPlant(X390)
    run(plant, (HOVER + 20, HOVER - 20, HOVER + 20, HOVER - 20), 0.05)
    # THEN pitch row [a, -a, a, -a]: tau_theta > 0, nose up, q > 0
    p, q, r = plant.body_rates_rad_s
    assert q > 0.1
    assert abs(p) < 1e-9
    assert abs(r) < 1e-9


def test_ccw_rotors_faster_yaws_nose_right():
    # GIVEN steady rotors 1, 2 (CCW) at 800 and 3, 4 (CW) at 690 rad/s (r_dot = 0)
    plant = QuadrotorPlant(X390)
    plant.set_state(rotor_speeds_rad_s=(800.0, 800.0, 690.0, 690.0))
    # THEN yaw row [c_r, c_r, -c_r, -c_r]: tau_psi = c_r c_t 2 (800^2 - 690^2)
    # = 0.016 * 5.3e-6 * 2 * 163900 = 0.02780 N m, no roll or pitch torque
    expected = 0.016 * 5.3e-6 * 2.0 * (800.0**2 - 690.0**2)
    assert close3(plant.torque_n_m, (0.0, 0.0, expected), 1e-12)
    # WHEN it flies on THEN the body yaws clockwise seen from above: r > 0
    run(plant, (800.0, 800.0, 690.0, 690.0), 0.1)
    assert plant.body_rates_rad_s[2] > 0.1


def test_spinning_up_ccw_rotors_adds_the_g2_reaction_torque():
    # GIVEN hover; WHEN motors 1 and 2 are commanded 100 rad/s faster
    plant = QuadrotorPlant(X390)
    plant.step((HOVER + 100.0, HOVER + 100.0, HOVER, HOVER))
    # THEN at the start of the step r_dot = 100 / 0.03 on motors 1, 2 and the G1 yaw term
    # is zero (equal speeds): tau_psi = J_r (r_dot1 + r_dot2) = 2e-5 * 6666.7 = 0.1333 N m
    assert plant.torque_n_m[2] == pytest.approx(2e-5 * 2.0 * 100.0 / 0.03)


def test_failed_motor_loses_its_thrust_and_torques():
    # GIVEN hover with motor 1 (front-right, CCW) failed
    plant = QuadrotorPlant(X390)
    plant.motor_efficiency = (0.0, 1.0, 1.0, 1.0)
    # WHEN its speed command jumps (the dead rotor's spin-up reacts on nothing)
    plant.step((HOVER + 100.0, HOVER, HOVER, HOVER))
    # THEN per-rotor thrust t = m g / 4 = 2.942 N: f = 3 t, tau_phi = a (t2 + t3 - t4) = a t,
    # tau_theta = a (-t2 + t3 - t4) = -a t, tau_psi = c_r (t2 - t3 - t4) = -c_r t, no G2 term
    t = X390.weight_n / 4.0
    a = X390.arm_moment_m
    assert plant.thrust_n == pytest.approx(3.0 * t)
    assert plant.torque_n_m == pytest.approx((a * t, -a * t, -0.016 * t))


def test_eq_1_and_the_accelerometer_for_a_tilted_vehicle_in_wind():
    # GIVEN a vehicle rolled 30 deg, rotating, flying through wind, rotors unequal
    wind = WindField(WindConfig(mean_m_s=(3.0, -2.0, 0.5)), seed=4)
    plant = QuadrotorPlant(X390, wind=wind)
    q0 = (math.cos(math.radians(15.0)), math.sin(math.radians(15.0)), 0.0, 0.0)
    plant.set_state(attitude_q=q0, velocity_m_s=(8.0, 1.0, -2.0), body_rates_rad_s=(0.5, -0.2, 0.1))
    # WHEN it steps once (the derived quantities describe the start of the step, q0)
    plant.step((700.0, 760.0, 720.0, 740.0))
    # THEN m a = -f R e3 + m g e3 + d_a (1), with R written out independently
    f = plant.thrust_n
    thrust = rotate(q0, (0.0, 0.0, -f))
    m = X390.mass_kg
    expected_a = tuple((t + d) / m for t, d in zip(thrust, plant.drag_force_n, strict=True))
    expected_a = (expected_a[0], expected_a[1], expected_a[2] + G)
    assert plant.acceleration_m_s2 == pytest.approx(expected_a, abs=1e-12)
    assert plant.external_force_n == pytest.approx(plant.drag_force_n, abs=1e-9)
    # and the accelerometer reads R^T (a - g e3): rotated back it gives a - g e3
    ax, ay, az = plant.acceleration_m_s2
    f_world = rotate(q0, plant.specific_force_body_m_s2)
    assert f_world == pytest.approx((ax, ay, az - G), abs=1e-12)
    # with 4 c_t r^2 summed over the rotor speeds at the start of the step (all hover)
    assert f == pytest.approx(4 * 5.3e-6 * HOVER**2)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.lists(st.floats(), min_size=4, max_size=4), min_size=1, max_size=20),
)
def test_rotor_speeds_never_leave_their_range(commands):
    # GIVEN any commands, including negative, huge, infinite and NaN (NaN idles the motor)
    plant = QuadrotorPlant(X390)
    for cmd in commands:
        # WHEN stepped THEN every rotor speed stays in [r_min, r_max] = [150, 1400] rad/s
        plant.step(tuple(cmd))
        assert all(150.0 <= r <= 1400.0 for r in plant.rotor_speeds_rad_s)


unit = st.floats(min_value=-1.0, max_value=1.0)


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(unit, unit, unit, unit).filter(lambda q: math.hypot(*q) > 0.1),
    st.tuples(*(st.floats(min_value=-20.0, max_value=20.0),) * 3),
    st.lists(st.floats(min_value=150.0, max_value=1400.0), min_size=4, max_size=4),
)
def test_quaternion_stays_unit_from_any_attitude(q, rates, cmd):
    # GIVEN any attitude (normalised by set_state), body rates up to 20 rad/s, any commands
    plant = QuadrotorPlant(X390)
    plant.set_state(attitude_q=q, body_rates_rad_s=rates)
    # WHEN stepped 50 times THEN |q| = 1 (renormalised every step)
    for _ in range(50):
        plant.step(tuple(cmd))
    assert math.hypot(*plant.attitude_q) == pytest.approx(1.0, abs=1e-12)


# -- ground -----------------------------------------------------------------------------


def test_vehicle_rests_on_the_ground_and_lifts_off_with_enough_thrust():
    # GIVEN the ground plane and a vehicle placed on it
    plant = QuadrotorPlant(X390, ground=True)
    # THEN it rests with the rotors idling
    assert plant.on_ground
    assert plant.rotor_speeds_rad_s == (150.0,) * 4
    # WHEN idling for 1 s THEN it stays put; the accelerometer reads 1 g up (-g on z_B)
    run(plant, (150.0,) * 4, 1.0)
    assert plant.on_ground
    assert plant.position_m == (0.0, 0.0, 0.0)
    assert close3(plant.specific_force_body_m_s2, (0.0, 0.0, -G), 1e-9)
    # the ground carries the weight less the idle thrust: d_f_z = -(m g - 4 c_t 150^2)
    idle_thrust = 4 * 5.3e-6 * 150.0**2
    assert plant.external_force_n[2] == pytest.approx(-(X390.weight_n - idle_thrust))
    # WHEN full thrust is commanded THEN it climbs (z < 0 in NED) and leaves the ground
    run(plant, (1400.0,) * 4, 0.5)
    assert not plant.on_ground
    assert plant.position_m[2] < -0.1


def test_landing_stops_at_the_ground_upright_keeping_the_heading():
    # GIVEN a vehicle 2 m up, tilted, yawed 1 rad, falling with the motors idling
    plant = QuadrotorPlant(X390, position_m=(0.0, 0.0, -2.0), ground=True)
    half = 0.5
    plant.set_state(
        attitude_q=(math.cos(half), 0.0, 0.0, math.sin(half)),
        velocity_m_s=(1.0, 0.0, 0.0),
    )
    assert not plant.on_ground
    # WHEN it drops for 1.5 s (reaches the ground after ~0.64 s)
    deepest = -math.inf
    for _ in range(1500):
        plant.step((150.0,) * 4)
        deepest = max(deepest, plant.position_m[2])
    # THEN it never goes below the plane, rests with no vertical speed, upright, yaw kept
    assert deepest == 0.0
    assert plant.on_ground
    assert plant.velocity_m_s[2] == 0.0
    assert plant.attitude_q == pytest.approx((math.cos(half), 0.0, 0.0, math.sin(half)))
    # horizontal motion decays with the ground friction time constant (0.1 s): ~0.9 s of
    # contact leaves well under 1 % of the speed
    assert abs(plant.velocity_m_s[0]) < 0.01


# -- wind -------------------------------------------------------------------------------


def gust_series(seed: int, steps: int, config: WindConfig, dt_s: float = 0.01):
    wind = WindField(config, seed)
    series = []
    for i in range(steps):
        series.append(wind.velocity_m_s(i * dt_s))
        wind.step(dt_s)
    return series


def test_wind_is_deterministic_per_seed():
    config = WindConfig(mean_m_s=(1.0, 0.0, 0.0), gust_std_m_s=1.0)
    assert gust_series(7, 1000, config) == gust_series(7, 1000, config)
    assert gust_series(7, 1000, config) != gust_series(8, 1000, config)


def test_gust_has_the_configured_stationary_std_and_correlation_time():
    # GIVEN sigma = 1.5 m/s, T = 0.5 s, sampled every 10 ms for 1000 s
    config = WindConfig(mean_m_s=(2.0, 0.0, -1.0), gust_std_m_s=1.5, gust_time_constant_s=0.5)
    series = gust_series(3, 100_000, config)
    north = [w[0] - 2.0 for w in series]
    # THEN ~1000 s / (2 T) = 1000 independent samples: the std estimate is within ~2 %
    for axis, mean in zip(range(3), (2.0, 0.0, -1.0), strict=True):
        values = [w[axis] for w in series]
        assert statistics.fmean(values) == pytest.approx(mean, abs=0.2)
        assert statistics.pstdev(values) == pytest.approx(1.5, rel=0.08)
    # and the autocorrelation at lag T is exp(-1) = 0.37
    lag = 50
    c = statistics.correlation(north[:-lag], north[lag:])
    assert c == pytest.approx(math.exp(-1.0), abs=0.08)


def test_plant_reads_the_wind_field_and_its_caller_advances_it():
    # GIVEN a gusty wind field shared by the simulation loop and the plant
    wind = WindField(WindConfig(mean_m_s=(1.0, 0.0, 0.0), gust_std_m_s=2.0), seed=9)
    plant = QuadrotorPlant(X390, wind=wind)
    before = wind.velocity_m_s(0.0)
    # WHEN the plant steps THEN it uses the current wind and leaves the gust alone
    plant.step((HOVER,) * 4)
    assert plant.wind_m_s == before
    assert wind.velocity_m_s(plant.t_s) == before
    # WHEN the loop advances the wind THEN the next step sees the new gust
    wind.step(plant.dt_s)
    plant.step((HOVER,) * 4)
    assert plant.wind_m_s == wind.velocity_m_s(plant.t_s) != before


def test_one_minus_cosine_gust_event_peaks_halfway():
    event = GustEvent(start_s=2.0, duration_s=1.0, peak_m_s=(0.0, 4.0, 0.0))
    wind = WindField(WindConfig(mean_m_s=(1.0, 0.0, 0.0), events=(event,)), seed=0)
    assert wind.velocity_m_s(1.9) == (1.0, 0.0, 0.0)
    assert wind.velocity_m_s(2.5) == pytest.approx((1.0, 4.0, 0.0))
    # (1 - cos(2 pi 0.25)) / 2 = 0.5 a quarter of the way in
    assert wind.velocity_m_s(2.25) == pytest.approx((1.0, 2.0, 0.0))
    assert wind.velocity_m_s(3.1) == (1.0, 0.0, 0.0)


# -- sensors ----------------------------------------------------------------------------


def test_sensor_config_rejects_negative_noise_and_probabilities_above_one():
    with pytest.raises(ValueError, match="gyro_noise_rad_s = -0.1 must be >= 0"):
        SensorConfig(gyro_noise_rad_s=-0.1)
    with pytest.raises(ValueError, match="outlier_probability = 2"):
        SensorConfig(outlier_probability=2.0)


def hovering_truth() -> QuadrotorPlant:
    plant = QuadrotorPlant(X390, position_m=(1.0, -2.0, -5.0), yaw_rad=0.4)
    plant.set_state(velocity_m_s=(0.5, 0.2, -0.1), body_rates_rad_s=(0.1, -0.2, 0.3))
    return plant


def test_sensors_are_deterministic_per_seed():
    def samples(seed):
        plant = hovering_truth()
        sensors = Sensors(SensorConfig(outlier_probability=0.1), seed, plant.dt_s)
        out = []
        for _ in range(300):
            plant.step((HOVER,) * 4)
            sensors.record(plant)
            out.append(sensors.measure())
        return out

    assert samples(5) == samples(5)
    assert samples(5) != samples(6)


def test_sensor_noise_has_the_configured_std():
    # GIVEN the default noise levels and a fixed truth
    plant = hovering_truth()
    sensors = Sensors(SensorConfig(), seed=11, plant_dt_s=plant.dt_s)
    sensors.record(plant)
    truth_q = plant.attitude_q
    w, x, y, z = truth_q
    errors: dict[str, list[float]] = {k: [] for k in ("pos", "vel", "att", "gyro", "acc")}
    # WHEN sampled 20000 times
    for _ in range(20_000):
        m = sensors.measure()
        errors["pos"] += [a - b for a, b in zip(m.position_m, plant.position_m, strict=True)]
        errors["vel"] += [a - b for a, b in zip(m.velocity_m_s, plant.velocity_m_s, strict=True)]
        errors["gyro"] += [a - b for a, b in zip(m.gyro_rad_s, plant.body_rates_rad_s, strict=True)]
        errors["acc"] += [
            a - b for a, b in zip(m.accel_body_m_s2, plant.specific_force_body_m_s2, strict=True)
        ]
        # small rotation vector of q_true^-1 (x) q_meas: twice its vector part
        mw, mx, my, mz = m.attitude_q
        errors["att"] += [
            2.0 * (w * mx - x * mw - y * mz + z * my),
            2.0 * (w * my + x * mz - y * mw - z * mx),
            2.0 * (w * mz - x * my + y * mx - z * mw),
        ]
        assert math.hypot(*m.attitude_q) == pytest.approx(1.0, abs=1e-12)
    # THEN each std is its sigma (60000 values: estimate within ~0.3 %, 3 % allowed)
    expected = {"pos": 0.02, "vel": 0.05, "att": 0.005, "gyro": 0.01, "acc": 0.2}
    for name, sigma in expected.items():
        assert statistics.fmean(errors[name]) == pytest.approx(0.0, abs=0.02 * sigma), name
        assert statistics.pstdev(errors[name]) == pytest.approx(sigma, rel=0.03), name


def test_outliers_occur_at_the_configured_rate_and_size():
    # GIVEN outlier probability 0.05 per sensor, spikes of 10 sigma
    plant = hovering_truth()
    sensors = Sensors(SensorConfig(outlier_probability=0.05), seed=2, plant_dt_s=plant.dt_s)
    sensors.record(plant)
    n = 20_000
    samples = [sensors.measure() for _ in range(n)]
    # THEN P(some of 5 sensors spikes) = 1 - 0.95^5 = 0.226 (binomial std 0.003)
    flagged = sum(m.outlier for m in samples) / n
    assert flagged == pytest.approx(1.0 - 0.95**5, abs=0.015)
    # and the position sensor spikes 5 % of the time by 10 sigma = 0.2 m per axis: an
    # error above 5 sigma = 0.1 m on every axis at once needs a spike (noise: p ~ 1e-6)
    spiked = [
        all(abs(a - b) > 0.1 for a, b in zip(m.position_m, plant.position_m, strict=True))
        for m in samples
    ]
    assert sum(spiked) / n == pytest.approx(0.05, abs=0.008)
    assert all(m.outlier for m, s in zip(samples, spiked, strict=True) if s)


def test_measurements_are_delayed_by_whole_plant_steps():
    # GIVEN a noise-free 20 ms delay at a 1 kHz plant (20 steps)
    quiet = SensorConfig(
        position_noise_m=0.0,
        velocity_noise_m_s=0.0,
        attitude_noise_rad=0.0,
        gyro_noise_rad_s=0.0,
        accel_noise_m_s2=0.0,
        delay_s=0.02,
    )
    plant = QuadrotorPlant(NO_DRAG, position_m=(0.0, 0.0, -50.0))
    plant.motor_efficiency = (0.0, 0.0, 0.0, 0.0)
    sensors = Sensors(quiet, seed=0, plant_dt_s=plant.dt_s)
    assert sensors.delay_steps == 20
    history = []
    # WHEN the vehicle falls for 100 steps, recorded every step
    for _ in range(100):
        plant.step((0.0,) * 4)
        sensors.record(plant)
        history.append((plant.t_s, plant.position_m, plant.velocity_m_s))
    m = sensors.measure()
    # THEN the measurement is the truth of 20 steps ago: t = 0.100 - 0.020 = 0.080 s,
    # z = -50 + g 0.08^2 / 2 = -49.96862 m
    t_s, position, velocity = history[-21]
    assert m.t_s == pytest.approx(0.080)
    assert m.t_s == t_s
    assert m.position_m == position
    assert m.velocity_m_s == velocity
    assert m.position_m[2] == pytest.approx(-50.0 + 0.5 * G * 0.08**2)
    assert not m.outlier


def test_an_inconsistent_estimator_reports_its_velocity_scaled_turned_and_biased():
    # GIVEN an estimate whose velocity reads 1 % fast, turned 0.01 rad from north towards
    # east, plus (0.02, -0.03, 0.01) m/s, no noise; the truth moving 7 m/s north, 1 m/s up
    from types import SimpleNamespace

    cfg = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0,
                       gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0, velocity_scale_error=0.01,
                       velocity_rotation_rad=0.01, velocity_bias_m_s=(0.02, -0.03, 0.01))
    sensors = Sensors(cfg, seed=0, plant_dt_s=0.001)
    truth = SimpleNamespace(t_s=0.0, position_m=(1.0, 2.0, -3.0), velocity_m_s=(7.0, 0.0, -1.0),
                            on_ground=False,
                            attitude_q=(1.0, 0.0, 0.0, 0.0), body_rates_rad_s=(0.0, 0.0, 0.0),
                            specific_force_body_m_s2=(0.0, 0.0, -G))
    sensors.record(truth)
    m = sensors.measure()
    # THEN north 7 1.01 cos 0.01 + 0.02 = 7.0896465 m/s, east 7 1.01 sin 0.01 - 0.03 =
    #      0.0406988 m/s, down -1 + 0.01 (vertical not scaled); the position is untouched
    assert m.velocity_m_s == pytest.approx((7.0896465, 0.0406988, -0.99), abs=1e-7)
    assert m.position_m == (1.0, 2.0, -3.0)


def test_a_wandering_velocity_bias_has_its_std_and_grows_with_speed():
    # GIVEN a noise-free estimate whose velocity bias wanders (std 0.17 m/s, tau 2.5 s) in
    #       proportion to the horizontal speed up to 3 m/s
    from types import SimpleNamespace

    cfg = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0,
                       gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0,
                       velocity_bias_walk_m_s=(0.17,) * 3, velocity_bias_tau_s=(2.5,) * 3,
                       velocity_bias_full_speed_m_s=3.0)

    def north_error(speed_m_s, dt_s, n):
        truth = SimpleNamespace(t_s=0.0, position_m=(0.0, 0.0, 0.0),
                                velocity_m_s=(speed_m_s, 0.0, 0.0), on_ground=False,
                                attitude_q=(1.0, 0.0, 0.0, 0.0), body_rates_rad_s=(0.0, 0.0, 0.0),
                                specific_force_body_m_s2=(0.0, 0.0, -G))
        sensors = Sensors(cfg, seed=3, plant_dt_s=dt_s)
        out = []
        for i in range(n):
            truth.t_s = i * dt_s
            sensors.record(truth)
            out.append(sensors.measure().velocity_m_s[0] - speed_m_s)
        return out

    # WHEN sampled at 25 Hz for 2000 s (800 correlation times) flying 7 m/s, at 1.5 m/s,
    #      and at rest
    fast = north_error(7.0, 0.04, 50_000)
    slow = north_error(1.5, 0.04, 50_000)
    rest = north_error(0.0, 0.04, 1_000)
    # THEN at 7 m/s its std is 0.17 m/s (800 independent stretches: estimate within ~5 %,
    # 15 % allowed) and it is correlated over seconds (1 s apart: exp(-1 / 2.5) = 0.670;
    # white: 0); at 1.5 m/s it is half that (the same draws: exactly half); at rest none
    assert statistics.pstdev(fast) == pytest.approx(0.17, rel=0.15)
    assert statistics.correlation(fast[:-25], fast[25:]) == pytest.approx(0.670, abs=0.03)
    assert slow == pytest.approx([0.5 * e for e in fast], abs=1e-12)
    assert max(map(abs, rest)) == 0.0


def test_a_wandering_velocity_bias_outlasts_the_speed_that_drove_it():
    # GIVEN the same noise-free estimate, flown 100 s at 7 m/s and then stopped
    from types import SimpleNamespace

    cfg = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0,
                       gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0,
                       velocity_bias_walk_m_s=(0.17,) * 3, velocity_bias_tau_s=(2.5,) * 3,
                       velocity_bias_full_speed_m_s=3.0)
    truth = SimpleNamespace(t_s=0.0, position_m=(0.0, 0.0, 0.0), velocity_m_s=(7.0, 0.0, 0.0),
                            on_ground=False,
                            attitude_q=(1.0, 0.0, 0.0, 0.0), body_rates_rad_s=(0.0, 0.0, 0.0),
                            specific_force_body_m_s2=(0.0, 0.0, -G))
    sensors = Sensors(cfg, seed=5, plant_dt_s=0.04)
    errors = []
    for i in range(2500 + 100):
        truth.t_s = i * 0.04
        if i == 2500:
            truth.velocity_m_s = (0.0, 0.0, 0.0)
        sensors.record(truth)
        measured = sensors.measure().velocity_m_s
        errors.append([m - t for m, t in zip(measured, truth.velocity_m_s, strict=True)])
    # WHEN it hovers: THEN what it held at the stop decays as exp(-t / 2.5 s), nothing new
    # added (EKF2 after the take-off transfer and the track's brake, measured: 0.2-0.65 m/s
    # kept into the hover for 0.7-4 s); 4 s later exp(-1.6) = 0.2019 of it
    at_stop = errors[2499]
    assert max(map(abs, at_stop)) > 0.01
    for k in (1, 25, 100):
        want = [b * math.exp(-k * 0.04 / 2.5) for b in at_stop]
        assert errors[2499 + k] == pytest.approx(want, abs=1e-12)


def _held_truth(on_ground):
    """A plant's truth held still and level at (0, 0, -10) m NED (its ``t_s`` to be set)."""
    from types import SimpleNamespace

    return SimpleNamespace(t_s=0.0, position_m=(0.0, 0.0, -10.0), velocity_m_s=(0.0, 0.0, 0.0),
                           on_ground=on_ground, attitude_q=(1.0, 0.0, 0.0, 0.0),
                           body_rates_rad_s=(0.0, 0.0, 0.0),
                           specific_force_body_m_s2=(0.0, 0.0, -G))


def test_a_wandering_velocity_bias_is_driven_per_axis_in_the_air_only():
    # GIVEN a noise-free estimate whose bias wanders at any speed (full_speed 0) with its own
    #       std and correlation time per axis, as PX4 SITL's EKF2 measured (0.17 / 0.31 /
    #       0.17 m/s, 3.6 / 7.6 / 1.9 s)

    cfg = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0,
                       gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0,
                       velocity_bias_walk_m_s=(0.17, 0.31, 0.17),
                       velocity_bias_tau_s=(3.6, 7.6, 1.9), velocity_bias_full_speed_m_s=0.0)

    def errors(on_ground, n):
        truth = _held_truth(on_ground)
        sensors = Sensors(cfg, seed=4, plant_dt_s=0.04)
        out = []
        for i in range(n):
            truth.t_s = i * 0.04
            sensors.record(truth)
            out.append(sensors.measure().velocity_m_s)
        return [list(axis) for axis in zip(*out, strict=True)]

    # WHEN it sits on the ground for 40 s, and hovers (speed 0) for 4000 s at 25 Hz
    ground = errors(True, 1_000)
    hover = errors(False, 100_000)
    # THEN on the ground it reads the truth exactly; in the hover each axis has its own std
    # (526 / 1000 / 2105 correlation times: within ~6 / 5 / 3 %, 15 % allowed) and its own
    # correlation 1 s apart (exp(-1 / tau) = 0.758 / 0.877 / 0.591)
    assert max(abs(e) for axis in ground for e in axis) == 0.0
    for axis, sigma, tau in zip(hover, (0.17, 0.31, 0.17), (3.6, 7.6, 1.9), strict=True):
        assert statistics.pstdev(axis) == pytest.approx(sigma, rel=0.15)
        assert statistics.correlation(axis[:-25], axis[25:]) == pytest.approx(
            math.exp(-1.0 / tau), abs=0.04)


PX4_WANDER = {"position_wander_m": (0.084, 0.166, 0.222),
              "position_wander_omega_rad_s": (0.72, 0.6, 0.6)}
"""The px4_sitl profiles' position wander (EKF2 minus SIH's truth, measured)."""


def _hover_positions(cfg, on_ground, n, seed=6, dt_s=0.04):
    """The position reported by ``n`` samples ``dt_s`` apart of a vehicle held at (0, 0,
    -10) m, per sample; and its velocities."""

    truth = _held_truth(on_ground)
    sensors = Sensors(cfg, seed=seed, plant_dt_s=dt_s)
    positions, velocities = [], []
    for i in range(n):
        truth.t_s = i * dt_s
        sensors.record(truth)
        m = sensors.measure()
        positions.append(m.position_m)
        velocities.append(m.velocity_m_s)
    return positions, velocities


def test_a_wandering_position_has_its_std_and_is_smooth_per_axis():
    # GIVEN a noise-free estimate whose position wanders as PX4 SITL's EKF2 measured
    #       (stds 0.084 / 0.166 / 0.222 m, natural frequencies 0.72 / 0.6 / 0.6 rad/s)
    cfg = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0, attitude_noise_rad=0.0,
                       gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0, **PX4_WANDER)
    # WHEN it hovers for 4000 s, sampled at 25 Hz, and sits on the ground for 40 s
    hover, hover_v = _hover_positions(cfg, False, 100_000)
    ground, _ = _hover_positions(cfg, True, 1_000)
    # THEN in the hover each axis has its std (some 800-1000 independent stretches: within
    # ~5 %, 15 % allowed), its correlation 1 s apart, (1 + w) exp(-w) = 0.837 / 0.878 /
    # 0.878, and over 200 ms it moves by sigma sqrt(2 (1 - (1 + 0.2 w) exp(-0.2 w))) =
    # 1.15 / 1.91 / 2.56 cm: smooth (a first-order process of that std and 1 s correlation
    # moves 2.22 / 3.76 / 5.03 cm); its velocity is off by the rate of that error: std
    # sigma w = 0.060 / 0.100 / 0.133 m/s, and nearly what the position's central difference
    # says (the noise kicks the rate at each sample); on the ground it is the truth
    offsets = (0.0, 0.0, -10.0)
    for axis in range(3):
        sigma = cfg.position_wander_m[axis]
        w = cfg.position_wander_omega_rad_s[axis]
        e = [p[axis] - offsets[axis] for p in hover]
        assert statistics.pstdev(e) == pytest.approx(sigma, rel=0.15)
        assert statistics.correlation(e[:-25], e[25:]) == pytest.approx(
            (1.0 + w) * math.exp(-w), abs=0.04)
        moved = math.sqrt(statistics.fmean(
            (b - a) ** 2 for a, b in zip(e[:-5], e[5:], strict=True)))
        want = sigma * math.sqrt(2.0 * (1.0 - (1.0 + 0.2 * w) * math.exp(-0.2 * w)))
        assert moved == pytest.approx(want, rel=0.15)
        v = [row[axis] for row in hover_v]
        assert statistics.pstdev(v) == pytest.approx(sigma * w, rel=0.15)
        rate = [(b - a) / 0.08 for a, b in zip(e[:-2], e[2:], strict=True)]
        assert statistics.correlation(v[1:-1], rate) > 0.95
    assert ground == [offsets] * len(ground)


def test_a_wandering_position_settles_on_the_ground_and_leaves_the_other_draws_alone():
    # GIVEN a noisy estimate (the default sensor noise) with and without the position wander
    noisy = SensorConfig()
    wandering = SensorConfig(**PX4_WANDER)
    # WHEN each flies (hovers) 200 s and then sits on the ground for 60 s

    def run(cfg):
        truth = _held_truth(False)
        sensors = Sensors(cfg, seed=8, plant_dt_s=0.04)
        out = []
        for i in range(6500):
            truth.t_s = i * 0.04
            truth.on_ground = i >= 5000
            sensors.record(truth)
            out.append(sensors.measure())
        return out

    plain, wander = run(noisy), run(wandering)
    # THEN attitude, gyro and accelerometer are the same draws in both, and position and
    # velocity differ by the wander and its rate alone: centimetres in the air; on the
    # ground it settles as the undriven pair does, within exp(-w t) (1 + w t), so after 60
    # s (w t >= 36) less than 1e-9 of it is left
    for a, b in zip(plain, wander, strict=True):
        assert (a.attitude_q, a.gyro_rad_s, a.accel_body_m_s2) == (
            b.attitude_q, b.gyro_rad_s, b.accel_body_m_s2)
    diff = [[q - p for p, q in zip((*a.position_m, *a.velocity_m_s),
                                   (*b.position_m, *b.velocity_m_s), strict=True)]
            for a, b in zip(plain, wander, strict=True)]
    assert max(abs(d[1]) for d in diff[:5000]) > 0.05
    assert max(abs(d[4]) for d in diff[:5000]) > 0.02
    assert max(abs(d) for d in diff[-1]) < 1e-9


def test_telemetry_delay_ages_what_is_reported_not_what_the_autopilot_flies_on():
    from offboard.config.controller import load_controller_config
    from sitl_plant.autopilot import make_autopilot

    # GIVEN 2 ms of sensing delay and 4 ms more of telemetry age, 1 ms plant steps
    sensors = SensorConfig(position_noise_m=0.0, velocity_noise_m_s=0.0,
                           attitude_noise_rad=0.0, gyro_noise_rad_s=0.0,
                           accel_noise_m_s2=0.0, delay_s=0.002, telemetry_delay_s=0.004)
    ap = make_autopilot("px4", load_vehicle("x390"), load_controller_config(),
                        sensors=sensors)
    ap.run_for(0.1)
    # THEN the autopilot's own loops see the truth of 2 steps ago, telemetry 6 steps ago
    now = ap.plant.t_s - 0.001  # measured at the start of the last 1 ms step
    assert ap.measurement.t_s == pytest.approx(now - 0.002, abs=1e-9)
    assert ap.reported.t_s == pytest.approx(now - 0.006, abs=1e-9)
