"""The pure control library (offboard.control): eqs (7), (10), (24)-(36) of the paper.

GIVEN/WHEN/THEN; expected values are worked out in the comments. The vehicle is the x390
preset: m = 1.2 kg, J = diag(0.0070, 0.0075, 0.0135) kg m^2, l = 0.195 m,
c_t = 5.3e-6 N/(rad/s)^2, c_r = 0.016 m, rotor speeds 150..1400 rad/s, thrust curve
factor 0.65, hover thrust u_h = 0.4436 (normalized). Gains are the shipped defaults
(offboard/defaults/controller.toml), read through load_controller_config; assertions
derive expected values from them, and the comments work the numbers for the values at
the time of writing (k_eta = (9, 9, 16), k_qt = 260, k_qy = 56, k_w = (20, 20, 10),
observer bandwidths 15 rad/s at 250 Hz and 60 rad/s at 1 kHz), so retuning a gain does
not break a test that is about a sign, a limit or a structure.

Frames: world NED, body FRD, Hamilton quaternions (w, x, y, z) rotating body to world.
A positive pitch rate raises the nose; a positive roll rate lowers the right side.
"""

from __future__ import annotations

import dataclasses
import math
import random
import statistics
import tomllib

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from offboard.config.controller import DEFAULT_PATH, load_controller_config
from offboard.config.schema import ConfigError
from offboard.control.allocation import Allocator, RotorGeometry
from offboard.control.aneso import Aneso3, ObserverGains
from offboard.control.attitude import (
    AttitudeGains,
    desired_attitude,
    flatness_rates,
    rate_setpoint,
    tilt_prioritized_error,
)
from offboard.control.cascade import make_position_controller, make_rate_loop
from offboard.control.pid import PidPositionController
from offboard.control.rate_loop import ObserverRateLoop, PidRateLoop
from offboard.control.rotation import (
    cross,
    dot,
    q_body_z,
    q_conj,
    q_from_axes,
    q_from_euler,
    q_mul,
    q_normalize,
    q_rotate,
    q_rotate_inv,
    q_to_euler,
    tilt_angle_rad,
)
from offboard.control.thrust_model import G_M_S2, ThrustModel
from offboard.control.translational import Drag, TrackingController, limit_thrust_vector
from offboard.trajectory.circle import Circle
from offboard.types import IDENTITY_Q, ZERO3, Reference, VehicleState
from sitl_plant.physics import load_vehicle

# --- the vehicle and the gains ------------------------------------------------------

MASS_KG = 1.2
INERTIA_KG_M2 = (0.0070, 0.0075, 0.0135)
ARM_M = 0.195
C_T = 5.3e-6
C_R = 0.016
R_MIN, R_MAX = 150.0, 1400.0
HOVER_U = load_vehicle("x390").hover_thrust_linear  # 11.768 / 41.552 = 0.2832
WEIGHT_N = MASS_KG * G_M_S2  # 11.768 N

CFG = load_controller_config()
THRUST_MODEL = ThrustModel(MASS_KG, HOVER_U)
GEOM = RotorGeometry(ARM_M, C_T, C_R, R_MIN, R_MAX)
A_ARM = ARM_M * math.sqrt(2.0) / 2.0  # 0.13789 m, the roll/pitch lever of G1 (7)
T_MIN = C_T * R_MIN**2  # 0.11925 N per rotor
T_MAX = C_T * R_MAX**2  # 10.388 N per rotor

DT_OUTER_S = 0.004  # 250 Hz
DT_INNER_S = 0.001  # 1 kHz

PROPERTY = settings(max_examples=60, deadline=None)
SLOW_PROPERTY = settings(max_examples=25, deadline=None)


# --- helpers, written independently of the code under test ------------------------


def close(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def q_close_up_to_sign(p, q, tol: float) -> bool:
    return close(p, q, tol) or close(p, tuple(-c for c in q), tol)


def neg(q):
    return tuple(-c for c in q)


def rotation_matrix(q):
    """R(q), body -> world, from the textbook formula (rows)."""
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def mat_vec(m, v):
    return tuple(sum(m[i][j] * v[j] for j in range(3)) for i in range(3))


def q_yaw(angle_rad: float):
    """Rotation about the (own) z axis."""
    return (math.cos(0.5 * angle_rad), 0.0, 0.0, math.sin(0.5 * angle_rad))


def q_axis_angle(axis, angle_rad: float):
    n = math.sqrt(dot(axis, axis))
    s = math.sin(0.5 * angle_rad) / n
    return (math.cos(0.5 * angle_rad), axis[0] * s, axis[1] * s, axis[2] * s)


def g1_forward(thrusts):
    """[f; tau] = G1 T of eq (7), PX4 quad-X numbering (1 FR, 2 RL, 3 FL, 4 RR)."""
    t1, t2, t3, t4 = thrusts
    a = A_ARM
    return (
        t1 + t2 + t3 + t4,
        (a * (-t1 + t2 + t3 - t4), a * (t1 - t2 + t3 - t4), C_R * (t1 + t2 - t3 - t4)),
    )


def g1_inverse(thrust_n, torque):
    """Unconstrained G1^-1: rows of G1 are orthogonal, norms^2 4, 4a^2, 4a^2, 4c_r^2."""
    f4 = thrust_n / 4.0
    px, py, pz = torque[0] / (4 * A_ARM), torque[1] / (4 * A_ARM), torque[2] / (4 * C_R)
    return (f4 - px + py + pz, f4 + px - py + pz, f4 + px + py - pz, f4 - px - py - pz)


unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def unit_quaternions(draw):
    q = (draw(unit), draw(unit), draw(unit), draw(unit))
    assume(sum(c * c for c in q) > 0.01)
    return q_normalize(q)


def vectors(bound: float):
    c = st.floats(-bound, bound, allow_nan=False)
    return st.tuples(c, c, c)


def hover_state(t_s: float = 0.0, position=ZERO3, q=IDENTITY_Q) -> VehicleState:
    return VehicleState(t_s, position, ZERO3, ZERO3, q, ZERO3)


# ==================================================================================
# rotation.py
# ==================================================================================


@PROPERTY
@given(unit_quaternions(), vectors(10.0))
def test_q_rotate_equals_rotation_matrix_and_q_from_axes_round_trips(q, v):
    # GIVEN a unit quaternion q and R(q) from the textbook formula
    r = rotation_matrix(q)
    # WHEN rotating v, and rebuilding q from R's columns
    cols = [tuple(r[i][j] for i in range(3)) for j in range(3)]
    q2 = q_from_axes(cols[0], cols[1], cols[2])
    # THEN q_rotate is R v, q_rotate_inv is R^T v, q_body_z is R's third column, and
    # q_from_axes gives back q up to sign, with w >= 0
    assert close(q_rotate(q, v), mat_vec(r, v), 1e-12)
    assert close(q_rotate_inv(q, q_rotate(q, v)), v, 1e-12)
    assert close(q_body_z(q), cols[2], 1e-12)
    assert close(q_body_z(q), q_rotate(q, (0.0, 0.0, 1.0)), 1e-12)
    assert q_close_up_to_sign(q2, q, 1e-9)
    assert q2[0] >= 0.0


def test_euler_conventions_worked_examples():
    # GIVEN yaw 90 deg: body x (nose) points east in NED
    assert close(q_rotate(q_from_euler(0.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0)),
                 (0.0, 1.0, 0.0), 1e-12)
    # GIVEN pitch -0.1 rad: the nose points down, i.e. has a positive NED z component
    # (R_y(theta) e1 = (cos theta, 0, -sin theta), -sin(-0.1) = +0.0998)
    assert close(q_rotate(q_from_euler(0.0, -0.1, 0.0), (1.0, 0.0, 0.0)),
                 (math.cos(0.1), 0.0, math.sin(0.1)), 1e-12)
    # GIVEN roll +0.2 rad: the right side (body y) goes down (+z)
    assert q_rotate(q_from_euler(0.2, 0.0, 0.0), (0.0, 1.0, 0.0))[2] > 0.0
    # tilt is the roll/pitch angle, not the heading
    assert tilt_angle_rad(q_from_euler(0.3, 0.0, 1.0)) == pytest.approx(0.3, abs=1e-12)


@PROPERTY
@given(
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
)
def test_euler_round_trip(roll, pitch, yaw):
    # GIVEN ZYX angles away from gimbal lock, WHEN converted to q and back
    q = q_from_euler(roll, pitch, yaw)
    # THEN q is unit and the angles come back
    assert sum(c * c for c in q) == pytest.approx(1.0, abs=1e-12)
    r2, p2, y2 = q_to_euler(q)
    tol = 1e-6  # asin near +-90 deg loses digits: d(asin) ~ 1/cos(pitch) <= 1e3
    assert abs(p2 - pitch) <= tol
    for a, b in ((r2, roll), (y2, yaw)):
        assert abs(math.remainder(a - b, 2 * math.pi)) <= tol


@PROPERTY
@given(unit_quaternions(), unit_quaternions(), unit_quaternions(), vectors(5.0))
def test_q_mul_associative_conj_inverse_and_composes_rotations(p, q, r, v):
    # (p q) r == p (q r)
    assert close(q_mul(q_mul(p, q), r), q_mul(p, q_mul(q, r)), 1e-12)
    # q q* == q* q == identity for a unit q
    assert close(q_mul(q, q_conj(q)), IDENTITY_Q, 1e-12)
    assert close(q_mul(q_conj(q), q), IDENTITY_Q, 1e-12)
    # (p q)* == q* p*
    assert close(q_conj(q_mul(p, q)), q_mul(q_conj(q), q_conj(p)), 1e-12)
    # R(p q) v == R(p) R(q) v: the product composes rotations in that order
    assert close(q_rotate(q_mul(p, q), v), q_rotate(p, q_rotate(q, v)), 1e-11)


def test_vector_helpers_worked():
    assert cross((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)) == (0.0, 0.0, 1.0)
    assert dot((1.0, 2.0, 3.0), (4.0, -5.0, 6.0)) == 12.0


# ==================================================================================
# thrust_model.py
# ==================================================================================


def test_thrust_model_hover_gives_weight_and_max_thrust_matches_rotors():
    # GIVEN the x390 curve, f = 0.65, u_h = 0.4436:
    # rel(u_h) = 0.65 u_h^2 + 0.35 u_h = 0.2832, T_max = m g / rel(u_h) = 41.55 N,
    # which is the four rotors at 1400 rad/s: 4 * 5.3e-6 * 1400^2 = 41.552 N.
    assert THRUST_MODEL.to_newtons(HOVER_U) == pytest.approx(WEIGHT_N, rel=1e-12)
    assert THRUST_MODEL.max_thrust_n == pytest.approx(4 * C_T * R_MAX**2, rel=1e-9)
    assert THRUST_MODEL.to_normalized(WEIGHT_N) == pytest.approx(HOVER_U, abs=1e-12)


@PROPERTY
@given(st.floats(0.0, 1.0), st.floats(0.05, 0.95))
def test_thrust_model_round_trip(u, u_h):
    tm = ThrustModel(MASS_KG, u_h)
    assert tm.to_normalized(tm.to_newtons(u)) == pytest.approx(u, abs=1e-12)


@PROPERTY
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_thrust_model_monotonic(u1, u2):
    assume(abs(u1 - u2) > 1e-9)
    lo, hi = min(u1, u2), max(u1, u2)
    tm = THRUST_MODEL
    assert tm.to_newtons(lo) < tm.to_newtons(hi)
    assert tm.to_normalized(tm.to_newtons(lo) * 0.999) <= tm.to_normalized(tm.to_newtons(hi))


def test_thrust_model_clamps():
    tm = THRUST_MODEL
    assert tm.to_newtons(-0.5) == 0.0
    assert tm.to_newtons(1.5) == pytest.approx(tm.max_thrust_n)
    assert tm.to_normalized(-3.0) == 0.0
    assert tm.to_normalized(0.0) == 0.0
    assert tm.to_normalized(10.0 * tm.max_thrust_n) == 1.0


def test_thrust_model_is_linear_in_the_autopilots_units():
    # GIVEN u_h = 0.5: T(u) = m g u / 0.5 (no curve: the autopilot applies it after its
    # mixer), so T(0.25) = m g / 2 = 5.884 N and T(1) = 2 m g
    tm = ThrustModel(MASS_KG, 0.5)
    assert tm.to_newtons(0.25) == pytest.approx(WEIGHT_N / 2, rel=1e-12)
    assert tm.max_thrust_n == pytest.approx(2 * WEIGHT_N, rel=1e-12)
    assert tm.to_normalized(WEIGHT_N * 1.5) == pytest.approx(0.75, rel=1e-12)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(hover_thrust=0.0),
        dict(hover_thrust=1.0),
        dict(hover_thrust=-0.2),
        dict(hover_thrust=1.3),
        dict(hover_thrust=float("nan")),
        dict(mass_kg=0.0),
    ],
)
def test_thrust_model_rejects_bad_parameters(kwargs):
    args = dict(mass_kg=MASS_KG, hover_thrust=HOVER_U) | kwargs
    with pytest.raises(ValueError):
        ThrustModel(**args)


# ==================================================================================
# aneso.py: ANESO (10) and the linear ESO
# ==================================================================================

OBS_T = CFG.observer_translational  # w0 = 15 rad/s, b = 1/m
OBS_R = CFG.observer_rotational  # w0 = 60 rad/s, b = 1


def run_observer(
    gains: ObserverGains, b: float, dt: float, seconds: float, disturbance,
    noise=None, spike=None, u: float = 0.3,
):
    """Simulate x' = u + b x2(t) exactly on each step (x2 held) and feed y = x + n.

    ``disturbance(t) -> x2``, ``noise(k, axis) -> n``, ``spike(k) -> extra y``; the three
    observer axes get the same plant and independent noise. Returns (t, x2, z2) samples.
    """
    obs = Aneso3(gains, b)
    x = 0.0
    out = []
    for k in range(round(seconds / dt)):
        t = k * dt
        d = disturbance(t)
        x += (u + b * d) * dt
        y = [x, x, x]
        if noise is not None:
            y = [x + noise(k, i) for i in range(3)]
        if spike is not None:
            y = [yi + spike(k) for yi in y]
        z2 = obs.update((y[0], y[1], y[2]), (u, u, u), dt)
        out.append((t + dt, disturbance(t + dt), z2))
    return out, obs


def test_linear_eso_gains_place_a_double_pole_at_minus_w0():
    # GIVEN w0 = 15 rad/s, b = 1/1.2: k1 = 2 w0 = 30 /s, k2 = w0^2 / b = 270
    w0 = OBS_T.bandwidth_rad_s
    obs = Aneso3(OBS_T.linear(), 1.0 / MASS_KG)
    assert obs.k1 == pytest.approx(2 * w0)
    assert obs.k2 == pytest.approx(w0**2 * MASS_KG)
    # error dynamics s^2 + k1 s + b k2 = s^2 + 30 s + 225 = (s + 15)^2
    assert obs.k1**2 - 4 * obs.b * obs.k2 == pytest.approx(0.0, abs=1e-9)


def test_linear_eso_converges_to_constant_disturbance_with_double_pole_response():
    # GIVEN x' = u + b x2 with x2 = D = 2 N constant, the observer starting at z2 = 0,
    # and a fine step (w0 h = 0.0015) so the discrete observer matches the continuous.
    # The error e2 = x2 - z2 obeys (s + w0)^2: e2(t) = D (1 + w0 t) exp(-w0 t), so
    # z2(1/w0) = D (1 - 2/e) = 0.528 N, z2(5/w0) = D (1 - 6 e^-5) = 1.919 N, and
    # z2(10/w0) = D (1 - 11 e^-10) = 1.99900 N.
    w0, d = OBS_T.bandwidth_rad_s, 2.0
    dt = 1e-4
    out, _ = run_observer(OBS_T.linear(), 1.0 / MASS_KG, dt, 10.0 / w0, lambda t: d)

    def z2_at(t):
        return out[round(t / dt) - 1][2]

    for t in (1.0 / w0, 2.0 / w0, 5.0 / w0, 10.0 / w0):
        expected = d * (1.0 - (1.0 + w0 * t) * math.exp(-w0 * t))
        assert z2_at(t) == pytest.approx((expected,) * 3, abs=0.01 * d)


@pytest.mark.parametrize("adaptive", [False, True], ids=["eso", "aneso"])
def test_observer_converges_at_250hz_without_noise(adaptive):
    # GIVEN the translational gains at 250 Hz and x2 = 2 N, no noise
    gains = OBS_T if adaptive else OBS_T.linear()
    assert gains.adaptive is adaptive
    out, obs = run_observer(gains, 1.0 / MASS_KG, DT_OUTER_S, 3.0, lambda t: 2.0)
    # THEN within 3 s (45 time constants) z2 = 2 N to 0.5 %. (ANESO's dead-zone lets z1
    # keep a small offset from y and z2 creeps the last ~0.1 % in stick-slip steps, but
    # the uncertainty estimate itself converges.)
    assert out[-1][2] == pytest.approx((2.0, 2.0, 2.0), abs=0.01)
    # and it has settled there, not passing through
    assert all(s[2] == pytest.approx((2.0, 2.0, 2.0), abs=0.01) for s in out[-250:])


@SLOW_PROPERTY
@given(
    seed=st.integers(0, 2**31),
    noise_m_s=st.floats(0.0, 0.5),
    amplitude_n=st.floats(0.0, 4.0),
    omega_rad_s=st.floats(0.1, 3.0),
    adaptive=st.booleans(),
)
def test_observer_estimate_bounded_under_bounded_noise_and_disturbance(
    seed, noise_m_s, amplitude_n, omega_rad_s, adaptive,
):
    # GIVEN a bounded disturbance x2 = A sin(w t) (|h| <= A w) and bounded uniform noise
    # |n| <= N on y (Theorem 1's inputs), over 20 s at 250 Hz.
    gains = OBS_T if adaptive else OBS_T.linear()
    rng = random.Random(seed)
    noise = [rng.uniform(-noise_m_s, noise_m_s) for _ in range(3 * 5000)]
    out, obs = run_observer(
        gains, 1.0 / MASS_KG, DT_OUTER_S, 20.0,
        lambda t: amplitude_n * math.sin(omega_rad_s * t),
        noise=lambda k, i: noise[3 * k + i],
    )
    err = [max(abs(z - x2) for z in z2) for _, x2, z2 in out]
    # THEN (ISS) the error stays below a gain on the inputs. Linear ESO: the noise ->
    # z2 transfer is k2 s / (s + w0)^2, whose impulse response has L1 norm
    # k2 (2/e) / w0 = 0.74 m w0 = 13.2 N per m/s; the disturbance -> error transfer
    # s (s + 2 w0) / (s + w0)^2 is below 1 for w <= w0 / 5. ANESO's corrections are a
    # clipped part of the linear ones (|sat(dz(e))| <= |e|), which costs phase at the
    # upper end (measured, shipped gains, no noise: error 0.41 A at w = 3 rad/s) but
    # never grows with time.
    # The 0.05 N is the initial-condition term: z1 starts at 0 while y already moved
    # by u dt, a 0.0012 m/s step whose z2 response peaks near 0.01 N.
    bound = 2.0 * amplitude_n + 0.74 * MASS_KG * OBS_T.bandwidth_rad_s * noise_m_s + 0.05
    assert max(err) <= bound
    # and it does not drift: the last quarter's RMS error is no worse than the second
    # quarter's (measured over 240 runs: ratio 0.91 .. 1.12; the max is noisier)
    q = len(err) // 4

    def rms(xs):
        return math.sqrt(sum(x * x for x in xs) / len(xs))

    assert rms(err[3 * q:]) <= 1.5 * rms(err[q:2 * q]) + 0.01 * bound
    # the adaptive levels stay finite and non-negative (first-order filters of |e|)
    assert all(math.isfinite(c) and c >= 0.0 for c in (*obs.s, *obs.d))


def test_outlier_spike_moves_aneso_much_less_than_eso():
    # GIVEN both observers converged on x2 = 2 N with 0.02 m/s background noise, and a
    # single 2 m/s outlier in y at t = 3 s.
    # The linear ESO's z2 jumps by k2 h * 2 m/s = 270 * 0.004 * 2 = 2.16 N in one step;
    # ANESO clips the correction to s (about 4 x mean |y - z1| ~ 0.05 m/s), so its
    # jump is at most k2 h s = 270 * 0.004 * 0.05 ~ 0.05 N: Remark 1's peak attenuation.
    rng = random.Random(1)
    noise = [rng.uniform(-0.02, 0.02) for _ in range(3 * 1000)]

    def deviation(gains):
        args = (gains, 1.0 / MASS_KG, DT_OUTER_S, 4.0, lambda t: 2.0)
        base, _ = run_observer(*args, noise=lambda k, i: noise[3 * k + i])
        hit, _ = run_observer(*args, noise=lambda k, i: noise[3 * k + i],
                              spike=lambda k: 2.0 if k == 750 else 0.0)
        return max(abs(a - b) for (_, _, za), (_, _, zb) in zip(base, hit, strict=True)
                   for a, b in zip(za, zb, strict=True))

    eso, aneso = deviation(OBS_T.linear()), deviation(OBS_T)
    k2 = OBS_T.bandwidth_rad_s**2 * MASS_KG
    assert eso == pytest.approx(k2 * DT_OUTER_S * 2.0, rel=0.05)
    assert aneso < 0.1 * eso


def test_aneso_estimate_smoother_than_eso_under_white_noise():
    # GIVEN x2 = 2 N and uniform white noise |n| <= 0.05 m/s on y, 6 s at 250 Hz.
    # WHEN measuring roughness: RMS of the finite-difference derivative of z2 after
    # the 2 s transient.
    # THEN ANESO's dead-zone removes the noise below d (~mean |n|), so its estimate is
    # markedly less rough (measured with the shipped gains: 4.3 vs 8.1 N/s), and not
    # less accurate (RMS error 0.040 vs 0.063 N).
    rng = random.Random(2)
    noise = [rng.uniform(-0.05, 0.05) for _ in range(3 * 1500)]

    def roughness_and_error(gains):
        out, _ = run_observer(gains, 1.0 / MASS_KG, DT_OUTER_S, 6.0, lambda t: 2.0,
                              noise=lambda k, i: noise[3 * k + i])
        z = [s[2] for s in out[500:]]
        dz = [(z[k + 1][i] - z[k][i]) / DT_OUTER_S for k in range(len(z) - 1) for i in range(3)]
        rms_rate = math.sqrt(sum(v * v for v in dz) / len(dz))
        rms_err = math.sqrt(sum((c - 2.0) ** 2 for zk in z for c in zk) / (3 * len(z)))
        return rms_rate, rms_err

    eso_rough, eso_err = roughness_and_error(OBS_T.linear())
    aneso_rough, aneso_err = roughness_and_error(OBS_T)
    # (0.8 leaves room for retuning Theta_D / Lambda_D; 0.53 with the shipped gains)
    assert aneso_rough < 0.8 * eso_rough
    assert aneso_err < eso_err


def test_linear_keeps_bandwidth_and_turns_adaptive_off():
    lin = OBS_R.linear()
    assert lin.adaptive is False
    assert lin.bandwidth_rad_s == OBS_R.bandwidth_rad_s
    a, b = Aneso3(OBS_R, 1.0), Aneso3(lin, 1.0)
    assert (a.k1, a.k2) == (b.k1, b.k2)
    assert lin.linear() == lin


def test_observer_rejects_non_positive_bandwidth():
    with pytest.raises(ValueError):
        Aneso3(ObserverGains(0.0), 1.0)


@pytest.mark.parametrize("adaptive", [False, True], ids=["eso", "aneso"])
def test_substepping_keeps_large_dt_stable(adaptive):
    # GIVEN the rotational observer, k1 = 120 /s, updated every 50 ms (dt k1 = 6):
    # one Euler step would have w0 dt = 3, pole 1 - 3 = -2, unstable (|z2| would grow
    # 2^60 in 3 s). The observer sub-steps n = ceil(6) = 6 times with h = 8.3 ms
    # (w0 h = 0.5, double pole at 0.5).
    gains = OBS_R if adaptive else OBS_R.linear()
    out, _ = run_observer(gains, 1.0, 0.05, 3.0, lambda t: 5.0, u=1.0)
    # THEN the estimate settles (stays bounded and stops moving)
    z = [s[2][0] for s in out]
    assert max(abs(c) for c in z) < 20.0
    assert max(z[-20:]) - min(z[-20:]) < 1e-6


@pytest.mark.parametrize("adaptive", [False, True], ids=["eso", "aneso"])
def test_substepping_estimate_is_unbiased(adaptive):
    # GIVEN x' = u + b x2 with x2 = 5 rad/s^2 constant and u = 1 rad/s^2 (x' = 6), sampled
    # every 50 ms (6 sub-steps). At 1 ms (no sub-stepping) z2 -> 5 exactly; with
    # constant x2 the model (9) holds exactly at every instant, so the sub-stepped
    # observer should converge to x2 too. (Regression: with y held over the sub-steps
    # the ramp looked like a staircase and the ESO settled at z2 = 0.74.)
    gains = OBS_R if adaptive else OBS_R.linear()
    fine, _ = run_observer(gains, 1.0, 0.001, 3.0, lambda t: 5.0, u=1.0)
    assert fine[-1][2][0] == pytest.approx(5.0, abs=0.01)
    coarse, _ = run_observer(gains, 1.0, 0.05, 3.0, lambda t: 5.0, u=1.0)
    assert coarse[-1][2][0] == pytest.approx(5.0, abs=0.05)


def test_observer_reset_sets_state_and_levels():
    obs = Aneso3(OBS_T, 1.0 / MASS_KG)
    obs.update((1.0, 2.0, 3.0), ZERO3, DT_OUTER_S)
    obs.reset((0.5, 0.0, -0.5), (1.0, 2.0, 3.0))
    assert obs.estimate == (1.0, 2.0, 3.0)
    assert obs.z1 == [0.5, 0.0, -0.5]
    assert obs.s == [OBS_T.s0] * 3 and obs.d == [OBS_T.d0] * 3


# ==================================================================================
# attitude.py: (27)-(29), flatness feed-forward, (32)-(35)
# ==================================================================================

ATT = CFG.attitude  # k_qt 260, k_qy 56, k_w (20, 20, 10), max (400, 400, 200) deg/s
K_ROLL = ATT.k_qt_rad_s2 / ATT.k_w_per_s[0]  # 13 /s per unit of q_et
K_PITCH = ATT.k_qt_rad_s2 / ATT.k_w_per_s[1]  # 13 /s
K_YAW = ATT.k_qy_rad_s2 / ATT.k_w_per_s[2]  # 5.6 /s per unit of q_ey


@PROPERTY
@given(unit_quaternions(), unit_quaternions(), vectors(3.0))
def test_rate_setpoint_and_tilt_error_invariant_to_quaternion_sign(q, q_d, w_r):
    # GIVEN any attitude and target; -q is the same rotation as q
    w = rate_setpoint(q, q_d, w_r, ATT)
    et, ey = tilt_prioritized_error(q, q_d)
    # THEN flipping either sign changes nothing (no unwinding)
    for qa, qb in ((neg(q), q_d), (q, neg(q_d)), (neg(q), neg(q_d))):
        assert close(rate_setpoint(qa, qb, w_r, ATT), w, 1e-9)
        et2, ey2 = tilt_prioritized_error(qa, qb)
        assert close(et2, et, 1e-12)
        assert ey2 == pytest.approx(ey, abs=1e-12)


@PROPERTY
@given(unit_quaternions(), unit_quaternions(), st.floats(-2 * math.pi, 2 * math.pi))
def test_tilt_error_independent_of_target_yaw(q, q_d, yaw):
    # GIVEN q_d rotated about its own z axis: q_d' = q_d (x) (cos a/2, 0, 0, sin a/2);
    # both have the same thrust axis, so the reduced-attitude error must be the same.
    q_d2 = q_mul(q_d, q_yaw(yaw))
    assert close(q_body_z(q_d2), q_body_z(q_d), 1e-12)
    et1, _ = tilt_prioritized_error(q, q_d)
    et2, _ = tilt_prioritized_error(q, q_d2)
    assert close(et1, et2, 1e-9)


@PROPERTY
@given(unit_quaternions(), st.floats(-0.2, 0.2))
def test_small_roll_error_commands_roll_rate_k_qt_over_k_w(q, roll_err):
    # GIVEN the target rolled by phi about the current body x axis: q_d = q (x) roll(phi)
    # THEN q_e = (cos phi/2, sin phi/2, 0, 0), q_et = (sin phi/2, 0, 0) and
    # w_cmd = (k_qt / k_w) q_et = 260 / 20 * sin(phi/2) = 13 sin(phi/2) rad/s on roll,
    # e.g. 0.6497 rad/s for phi = 0.1 rad, same sign as phi; nothing on pitch and yaw.
    q_d = q_mul(q, q_axis_angle((1.0, 0.0, 0.0), roll_err))
    et, ey = tilt_prioritized_error(q, q_d)
    assert close(et, (math.sin(roll_err / 2), 0.0, 0.0), 1e-12)
    assert ey == pytest.approx(0.0, abs=1e-12)
    w = rate_setpoint(q, q_d, ZERO3, ATT)
    expected = ATT.k_qt_rad_s2 / ATT.k_w_per_s[0] * math.sin(roll_err / 2)
    assert close(w, (expected, 0.0, 0.0), 1e-12)


def test_small_roll_error_worked_value():
    q_d = q_from_euler(0.1, 0.0, 0.0)
    w = rate_setpoint(IDENTITY_Q, q_d, ZERO3, ATT)
    # 13 sin(0.05) = 0.6497 rad/s
    assert w[0] == pytest.approx(K_ROLL * math.sin(0.05), rel=1e-12)


@PROPERTY
@given(unit_quaternions(), st.floats(-3.0, 3.0))
def test_pure_yaw_error_gives_only_yaw_rate(q, yaw_err):
    # GIVEN q_d = q (x) yaw(psi): q_e = (cos psi/2, 0, 0, sin psi/2), no tilt error;
    # sgn(q_ew) q_ey = sin(psi/2) for |psi| < pi, so
    # w_cmd = (0, 0, k_qy / k_w sin(psi/2)) = (0, 0, 5.6 sin(psi/2)).
    # (clipped to the 200 deg/s = 3.49 rad/s yaw-rate limit beyond |psi| = 77 deg)
    q_d = q_mul(q, q_yaw(yaw_err))
    et, ey = tilt_prioritized_error(q, q_d)
    assert close(et, ZERO3, 1e-12)
    assert ey == pytest.approx(math.sin(yaw_err / 2), abs=1e-12)
    w = rate_setpoint(q, q_d, ZERO3, ATT)
    assert abs(w[0]) <= 1e-12 and abs(w[1]) <= 1e-12
    lim = ATT.max_rate_rad_s[2]
    expected = max(-lim, min(lim, K_YAW * math.sin(yaw_err / 2)))
    assert w[2] == pytest.approx(expected, abs=1e-12)


def test_yaw_error_takes_the_short_way_round():
    # GIVEN a target 350 deg (= -10 deg) of yaw away: command a negative yaw rate
    w = rate_setpoint(IDENTITY_Q, q_yaw(math.radians(350.0)), ZERO3, ATT)
    # 5.6 * sin(-5 deg) = -0.488 rad/s
    assert w[2] == pytest.approx(-K_YAW * math.sin(math.radians(5.0)), abs=1e-12)


def test_rate_feed_forward_passes_through_at_zero_error():
    # GIVEN q = q_d: w_cmd = w_r exactly
    q = q_from_euler(0.3, -0.2, 1.0)
    assert close(rate_setpoint(q, q, (0.5, -1.0, 0.25), ATT), (0.5, -1.0, 0.25), 1e-12)


@PROPERTY
@given(unit_quaternions(), unit_quaternions(), vectors(50.0))
def test_rate_setpoint_respects_limits(q, q_d, w_r):
    gains = AttitudeGains(260.0, 56.0, (20.0, 20.0, 10.0), (1.0, 2.0, 0.5))
    w = rate_setpoint(q, q_d, w_r, gains)
    for wi, lim in zip(w, gains.max_rate_rad_s, strict=True):
        assert -lim <= wi <= lim
    w = rate_setpoint(q, q_d, w_r, ATT)
    for wi, lim in zip(w, ATT.max_rate_rad_s, strict=True):
        assert -lim <= wi <= lim


def test_upside_down_error_picks_a_tilt_axis():
    # GIVEN q_e = (0, 1, 0, 0): a 180 deg roll, q_ew = q_ez = 0, (33) divides by zero
    et, ey = tilt_prioritized_error(IDENTITY_Q, (0.0, 1.0, 0.0, 0.0))
    assert all(math.isfinite(c) for c in (*et, ey))
    assert et == (1.0, 0.0, 0.0)


@st.composite
def thrust_directions(draw):
    tilt = draw(st.floats(0.0, math.radians(80.0)))
    azimuth = draw(st.floats(-math.pi, math.pi))
    return (math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth),
            math.cos(tilt))


@PROPERTY
@given(thrust_directions(), st.floats(-math.pi, math.pi))
def test_desired_attitude_has_thrust_axis_and_heading(z_bd, yaw):
    q_d, xb, yb = desired_attitude(z_bd, yaw)
    # THEN R(q_d) = [x_Bd, y_Bd, z_Bd] (29), a right-handed orthonormal frame
    assert sum(c * c for c in q_d) == pytest.approx(1.0, abs=1e-12)
    assert close(q_body_z(q_d), z_bd, 1e-9)
    assert close(q_rotate(q_d, (1.0, 0.0, 0.0)), xb, 1e-9)
    assert close(q_rotate(q_d, (0.0, 1.0, 0.0)), yb, 1e-9)
    assert close(cross(xb, yb), z_bd, 1e-9)
    # and x_Bd lies in the vertical plane of the heading, pointing forward:
    # x_Bd = (y_C x z_B)/|.| is normal to y_C, and x_Bd . x_C = z_B . e3 > 0
    assert abs(xb[0] * -math.sin(yaw) + xb[1] * math.cos(yaw)) <= 1e-9
    heading = math.atan2(xb[1], xb[0])
    assert abs(math.remainder(heading - yaw, 2 * math.pi)) <= 1e-9


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -2, 3)])
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, 2.5, 1e-8])
def test_q_from_axes_every_shepperd_branch(axis, angle):
    # 180 deg rotations (trace -1) exercise the three non-trace branches
    q = q_axis_angle(axis, angle)
    cols = [q_rotate(q, e) for e in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
    assert q_close_up_to_sign(q_from_axes(*cols), q, 1e-9)


def test_desired_attitude_level_is_pure_yaw():
    q_d, xb, yb = desired_attitude((0.0, 0.0, 1.0), 0.7)
    assert q_close_up_to_sign(q_d, q_yaw(0.7), 1e-12)
    assert close(xb, (math.cos(0.7), math.sin(0.7), 0.0), 1e-12)


def test_desired_attitude_rejects_thrust_along_heading_normal():
    # z_Bd parallel to y_Cd = (-sin psi, cos psi, 0): heading undefined
    with pytest.raises(ValueError):
        desired_attitude((0.0, 1.0, 0.0), 0.0)


def test_flatness_rates_jerk_north_pitches_nose_down():
    # GIVEN level hover, yaw 0 (x_B = north, y_B = east, z_B = down), f = m g, and a
    # reference jerk of 2 m/s^3 north.
    # Differentiating f z_B = m (g e3 - a) gives f z_B' = -m j (f' along z_B), with
    # z_B' = w_y x_B - w_x y_B, so w_y = -m (j . x_B) / f = -1.2 * 2 / 11.768
    # = -0.2039 rad/s: negative pitch rate, nose down, tilting the thrust (-z_B) north.
    w = flatness_rates(WEIGHT_N, MASS_KG, (2.0, 0.0, 0.0), 0.0,
                       (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), 0.0)
    assert close(w, (0.0, -2.0 * MASS_KG / WEIGHT_N, 0.0), 1e-12)
    assert w[1] == pytest.approx(-0.2039, abs=1e-4)
    # jerk east rolls right (positive roll rate): w_x = m (j . y_B) / f
    w = flatness_rates(WEIGHT_N, MASS_KG, (0.0, 2.0, 0.0), 0.0,
                       (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), 0.0)
    assert w[0] == pytest.approx(2.0 * MASS_KG / WEIGHT_N, rel=1e-12)
    # and the yaw rate passes through when level
    w = flatness_rates(WEIGHT_N, MASS_KG, ZERO3, 0.4,
                       (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), 0.0)
    assert close(w, (0.0, 0.0, 0.4), 1e-12)


def body_rates_by_finite_difference(q_of_t, h: float = 1e-5):
    """w = 2 vec(q* (x) q') from q' = (1/2) q (x) [0, w] (eq (2)), central difference."""
    q0, qm, qp = q_of_t(0.0), q_of_t(-h), q_of_t(h)
    if dot(qm[1:], q0[1:]) + qm[0] * q0[0] < 0.0:
        qm = neg(qm)
    if dot(qp[1:], q0[1:]) + qp[0] * q0[0] < 0.0:
        qp = neg(qp)
    qdot = tuple((a - b) / (2 * h) for a, b in zip(qp, qm, strict=True))
    e = q_mul(q_conj(q0), qdot)
    return (2 * e[1], 2 * e[2], 2 * e[3])


def test_flatness_pitch_rate_matches_finite_difference_of_desired_attitude():
    # GIVEN a(t) = (2 t, 0, 0): the jerk-north case above, followed along the trajectory
    def q_of_t(t):
        thrust = (-MASS_KG * 2.0 * t, 0.0, MASS_KG * G_M_S2)
        f = math.sqrt(dot(thrust, thrust))
        return desired_attitude(tuple(c / f for c in thrust), 0.0)[0]

    w_fd = body_rates_by_finite_difference(q_of_t)
    assert w_fd[1] < 0.0  # nose down
    assert close(w_fd, (0.0, -2.0 * MASS_KG / WEIGHT_N, 0.0), 1e-6)


@PROPERTY
@given(
    accel=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-5, 5)),
    jerk=vectors(20.0),
    yaw=st.floats(-math.pi, math.pi),
    yaw_rate=st.floats(-2.0, 2.0),
)
def test_flatness_rates_match_finite_difference_of_desired_attitude(
    accel, jerk, yaw, yaw_rate,
):
    # GIVEN a(t) = a0 + j t and psi(t) = psi0 + psi' t, q_d(t) from (26)-(29) with
    # d_f = 0; THEN flatness_rates at t = 0 is the body rate of q_d(t).
    def thrust_at(t):
        return (MASS_KG * -(accel[0] + jerk[0] * t), MASS_KG * -(accel[1] + jerk[1] * t),
                MASS_KG * (G_M_S2 - accel[2] - jerk[2] * t))

    def q_of_t(t):
        th = thrust_at(t)
        f = math.sqrt(dot(th, th))
        return desired_attitude(tuple(c / f for c in th), yaw + yaw_rate * t)[0]

    th = thrust_at(0.0)
    f = math.sqrt(dot(th, th))
    zb = tuple(c / f for c in th)
    _, xb, yb = desired_attitude(zb, yaw)
    w = flatness_rates(f, MASS_KG, jerk, yaw_rate, xb, yb, zb, yaw)
    assert close(w, body_rates_by_finite_difference(q_of_t), 1e-4)


@pytest.mark.parametrize("controller", ["proposed", "tc_eso"])
def test_rate_feed_forward_follows_the_turning_drag_compensation(controller):
    # GIVEN a known drag D(v) = -(1.0 + 0.05 |v|) v and the vehicle exactly on a 0.5 g
    #       circle (R 10 m, 7 m/s, cruise), level with the thrust direction (26) asks for:
    #       z_B(t) along m (g e3 - a_r(t)) + D(v_r(t)), the observer's own part zero
    drag = Drag(1.0, 0.05)
    circle = Circle((0.0, 0.0, -10.0), 10.0, 7.0, 3.0, 9.0)
    t0 = 6.0

    def thrust_at(t):
        r = circle.sample(t)
        d = drag.force_n(r.velocity_m_s)
        return (-MASS_KG * r.acceleration_m_s2[0] + d[0],
                -MASS_KG * r.acceleration_m_s2[1] + d[1],
                MASS_KG * (G_M_S2 - r.acceleration_m_s2[2]) + d[2])

    def q_of_t(t):
        th = thrust_at(t)
        f = math.sqrt(dot(th, th))
        return desired_attitude(tuple(c / f for c in th), circle.sample(t).yaw_rad)[0]

    ref = circle.sample(t0)
    state = VehicleState(t0, ref.position_m, ref.velocity_m_s, ref.acceleration_m_s2,
                         q_of_t(t0), ZERO3)
    ctrl = make_position_controller(controller, CFG, MASS_KG, THRUST_MODEL, drag)
    sp = ctrl.update(state, ref, DT_OUTER_S)
    # THEN the commanded body rates are the rate of that direction (central difference of
    # q_d(t)), which turns with the drag compensation as well as with the jerk (0.65 rad/s
    # here; from the jerk alone the feed-forward gave 0.26)
    expected = body_rates_by_finite_difference(lambda t: q_of_t(t0 + t))
    assert math.hypot(*expected) > 0.5
    assert close(sp.body_rates_rad_s, expected, 2e-3)


def test_flatness_rates_without_thrust_returns_yaw_rate_only():
    w = flatness_rates(0.0, MASS_KG, (5.0, 5.0, 5.0), 0.3,
                       (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), 0.0)
    assert w == (0.0, 0.0, 0.3)


# ==================================================================================
# allocation.py: G1^-1 of (7) with tilt-prioritized desaturation
# ==================================================================================

ALLOC = Allocator(GEOM)


def rotor_thrusts(speeds):
    return tuple(C_T * r * r for r in speeds)


def test_unsaturated_demand_is_reproduced_exactly():
    # GIVEN hover thrust 11.768 N and a small torque (0.1, -0.05, 0.02) N m:
    # per rotor 2.942 N -+ 0.1/(4a) = 0.181 -+ 0.05/(4a) = 0.091 -+ 0.02/(4 c_r) = 0.313,
    # all within [0.119, 10.388] N.
    tau = (0.1, -0.05, 0.02)
    out = ALLOC.allocate(WEIGHT_N, tau)
    assert not out.saturated
    assert out.thrust_n == pytest.approx(WEIGHT_N, abs=1e-12)
    assert close(out.torque_n_m, tau, 1e-12)
    f, torque = g1_forward(rotor_thrusts(out.rotor_speeds_rad_s))
    assert f == pytest.approx(WEIGHT_N, abs=1e-9)
    assert close(torque, tau, 1e-12)
    assert close(rotor_thrusts(out.rotor_speeds_rad_s), g1_inverse(WEIGHT_N, tau), 1e-12)


def test_hover_rotor_speed():
    # sqrt(m g / (4 c_t)) = sqrt(11.768 / 2.12e-5) = 745.1 rad/s on every rotor
    out = ALLOC.allocate(WEIGHT_N, ZERO3)
    expected = math.sqrt(WEIGHT_N / (4 * C_T))
    assert expected == pytest.approx(745.1, abs=0.1)
    assert close(out.rotor_speeds_rad_s, (expected,) * 4, 1e-9)


@pytest.mark.parametrize(
    "torque, faster, slower",
    [
        # positive roll (right side down): the left rotors push more, 2 (RL) and 3 (FL)
        ((0.2, 0.0, 0.0), (1, 2), (0, 3)),
        # positive pitch (nose up): the front rotors 1 (FR) and 3 (FL)
        ((0.0, 0.2, 0.0), (0, 2), (1, 3)),
        # positive yaw (clockwise seen from above): the CCW rotors 1 and 2, whose drag
        # reaction on the frame is clockwise
        ((0.0, 0.0, 0.05), (0, 1), (2, 3)),
    ],
    ids=["roll", "pitch", "yaw"],
)
def test_allocation_signs_follow_g1(torque, faster, slower):
    out = ALLOC.allocate(WEIGHT_N, torque)
    hover = math.sqrt(WEIGHT_N / (4 * C_T))
    r = out.rotor_speeds_rad_s
    assert all(r[i] > hover + 1.0 for i in faster)
    assert all(r[i] < hover - 1.0 for i in slower)
    assert close(out.torque_n_m, torque, 1e-12)


def test_yaw_is_given_up_first():
    # GIVEN hover thrust, a roll/pitch torque that fits and 0.5 N m of yaw that cannot
    # (0.5 / (4 c_r) = 7.8 N per rotor). Roll/pitch per rotor: px = 0.3/(4a) = 0.544,
    # py = 0.2/(4a) = 0.363; rotor 4 (RR, CW) sits at T4 = 2.942 - px - py = 2.036 N and
    # its yaw share is -7.8 k, so k = (T4 - T_min) / 7.8 = 0.246 and tau_z = 0.123 N m.
    tau = (0.3, 0.2, 0.5)
    out = ALLOC.allocate(WEIGHT_N, tau)
    assert out.saturated
    assert out.thrust_n == pytest.approx(WEIGHT_N, abs=1e-9)
    assert out.torque_n_m[0] == pytest.approx(0.3, abs=1e-9)
    assert out.torque_n_m[1] == pytest.approx(0.2, abs=1e-9)
    px, py, pz = 0.3 / (4 * A_ARM), 0.2 / (4 * A_ARM), 0.5 / (4 * C_R)
    k = (WEIGHT_N / 4 - px - py - T_MIN) / pz
    assert k == pytest.approx(0.246, abs=1e-3)
    assert out.torque_n_m[2] == pytest.approx(k * 0.5, rel=1e-9)
    assert out.rotor_speeds_rad_s[3] == pytest.approx(R_MIN, rel=1e-9)


def test_roll_pitch_scaled_keeping_direction_when_it_cannot_fit():
    # GIVEN hover thrust and (3, -1.5) N m of roll/pitch: px = 5.44, py = -2.72, rotor
    # deltas (-8.16, 8.16, 2.72, -2.72) N around 2.942 N: over the top (2.94 + 8.16 >
    # 10.39) and under the bottom (2.94 - 8.16 < 0.12) at once, so no collective shift
    # helps; the roll/pitch vector is scaled by (2.942 - 0.119) / 8.159 = 0.346.
    tau = (3.0, -1.5, 0.0)
    out = ALLOC.allocate(WEIGHT_N, tau)
    assert out.saturated
    tx, ty, _ = out.torque_n_m
    k = (WEIGHT_N / 4 - T_MIN) / ((3.0 + 1.5) / (4 * A_ARM))
    assert k == pytest.approx(0.346, abs=1e-3)
    assert (tx, ty) == pytest.approx((3.0 * k, -1.5 * k), rel=1e-9)
    assert tx / ty == pytest.approx(-2.0, rel=1e-12)
    assert out.thrust_n == pytest.approx(WEIGHT_N, abs=1e-9)


def test_roll_pitch_kept_by_shifting_collective_near_full_thrust():
    # GIVEN 38 N (per rotor 9.5 N) and 0.5 N m roll (+-0.9065 N per rotor): the fast
    # rotors would need 10.4065 N, 0.0185 N over T_max = 10.388 N. The collective is
    # lowered by 4 * 0.0185 = 0.074 N and the roll torque delivered in full.
    out = ALLOC.allocate(38.0, (0.5, 0.0, 0.0))
    over = 38.0 / 4 + 0.5 / (4 * A_ARM) - T_MAX
    assert over == pytest.approx(0.0185, abs=1e-3)
    assert out.saturated
    assert close(out.torque_n_m, (0.5, 0.0, 0.0), 1e-9)
    assert out.thrust_n == pytest.approx(38.0 - 4 * over, rel=1e-9)


def test_collective_clamped_to_rotor_range():
    hi = ALLOC.allocate(100.0, ZERO3)
    assert hi.saturated and hi.thrust_n == pytest.approx(4 * T_MAX)
    lo = ALLOC.allocate(0.0, ZERO3)
    assert lo.saturated and lo.thrust_n == pytest.approx(4 * T_MIN)
    assert ALLOC.rotor_thrust_limits_n == pytest.approx((T_MIN, T_MAX))


@settings(max_examples=300, deadline=None)
@given(
    thrust=st.floats(0.0, 50.0),
    tau_xy=st.tuples(st.floats(-4.0, 4.0), st.floats(-4.0, 4.0)),
    tau_z=st.floats(-1.0, 1.0),
)
def test_allocation_properties(thrust, tau_xy, tau_z):
    tau = (tau_xy[0], tau_xy[1], tau_z)
    out = ALLOC.allocate(thrust, tau)
    # rotor limits always hold
    for r in out.rotor_speeds_rad_s:
        assert R_MIN * (1 - 1e-12) <= r <= R_MAX * (1 + 1e-12)
    # what is reported is what the rotors produce
    f, torque = g1_forward(rotor_thrusts(out.rotor_speeds_rad_s))
    assert f == pytest.approx(out.thrust_n, abs=1e-9)
    assert close(torque, out.torque_n_m, 1e-9)
    # roll/pitch: same direction, never larger; yaw: same sign, never larger
    tx, ty, tz = out.torque_n_m
    assert abs(tx * tau[1] - ty * tau[0]) <= 1e-9 * (1 + abs(tau[0]) + abs(tau[1]))
    assert tx * tau[0] + ty * tau[1] >= -1e-12
    assert math.hypot(tx, ty) <= math.hypot(tau[0], tau[1]) + 1e-9
    assert tz * tau[2] >= -1e-12 and abs(tz) <= abs(tau[2]) + 1e-9
    # not flagged => reproduced exactly; changed => flagged
    changed = abs(out.thrust_n - thrust) > 1e-9 or not close(out.torque_n_m, tau, 1e-9)
    if not out.saturated:
        assert not changed
    if changed:
        assert out.saturated
    # a demand whose exact G1^-1 is outside the rotor range is changed and flagged
    exact = g1_inverse(thrust, tau)
    if min(min(t - T_MIN, T_MAX - t) for t in exact) < -1e-9:
        assert out.saturated and changed


@PROPERTY
@given(
    thrust=st.floats(4 * T_MIN, 4 * T_MAX),
    tau_xy=st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6)),
    tau_z=st.floats(-0.1, 0.1),
)
def test_allocation_feasible_demand_is_exact(thrust, tau_xy, tau_z):
    # GIVEN a demand whose exact G1^-1 fits the rotor range even before yaw is added
    # (roll/pitch alone and roll/pitch + yaw both fit), THEN it is reproduced exactly
    # and not flagged.
    tau = (tau_xy[0], tau_xy[1], tau_z)
    no_yaw = g1_inverse(thrust, (tau[0], tau[1], 0.0))
    exact = g1_inverse(thrust, tau)
    assume(min(min(t - T_MIN, T_MAX - t) for t in (*no_yaw, *exact)) > 1e-9)
    out = ALLOC.allocate(thrust, tau)
    assert not out.saturated
    assert out.thrust_n == pytest.approx(thrust, abs=1e-9)
    assert close(out.torque_n_m, tau, 1e-9)


def test_feasible_demand_is_reproduced_exactly_even_when_yaw_brings_it_in_range():
    # GIVEN 31 N and tau = (1.0, 0.5, 0.0625) N m. Exact G1^-1 per rotor:
    # 7.75 -+ 1.813 -+ 0.907 -+ 0.977 = (7.820, 9.633, 9.493, 4.054) N, all inside
    # [0.119, 10.388] N: the rotors can produce this demand exactly.
    # Roll/pitch alone would put rotor 3 at 7.75 + 2.720 = 10.470 N > T_max; its
    # -0.977 N of yaw (CW rotor) brings it back to 9.493 N.
    tau = (1.0, 0.5, 0.0625)
    exact = g1_inverse(31.0, tau)
    assert all(T_MIN < t < T_MAX for t in exact)
    out = ALLOC.allocate(31.0, tau)
    # THEN thrust and torque are as demanded, unflagged (got: 30.67 N, saturated)
    assert out.thrust_n == pytest.approx(31.0, abs=1e-9)
    assert close(out.torque_n_m, tau, 1e-9)
    assert not out.saturated


@PROPERTY
@given(thrust=st.floats(4 * T_MIN + 1.0, 4 * T_MAX - 1.0), tau_z=st.floats(-1.0, 1.0))
def test_pure_yaw_saturation_keeps_collective(thrust, tau_z):
    # GIVEN a feasible collective and only yaw: yaw's pattern (+,+,-,-) sums to zero
    # thrust and zero roll/pitch torque, so giving it up never touches those.
    out = ALLOC.allocate(thrust, (0.0, 0.0, tau_z))
    assert out.thrust_n == pytest.approx(thrust, abs=1e-9)
    assert close(out.torque_n_m[:2], (0.0, 0.0), 1e-9)


# ==================================================================================
# rate_loop.py: (31), (36) and the PX4 rate PID
# ==================================================================================


def simulate_rate_loop(loop, disturbance, seconds, rate_cmd=ZERO3, motor_tau_s=0.0):
    """J w' = tau_rotor + J d_l at 1 kHz; tau_rotor follows the command through the
    motors' first-order lag (none when motor_tau_s = 0). Returns the gyro history."""
    w = list(ZERO3)
    tau_rotor = list(ZERO3)
    hist = []
    a = 1.0 - math.exp(-DT_INNER_S / motor_tau_s) if motor_tau_s > 0 else 1.0
    for _ in range(round(seconds / DT_INNER_S)):
        tau_cmd = loop.update((w[0], w[1], w[2]), rate_cmd, DT_INNER_S)
        loop.applied(tau_cmd)
        for i in range(3):
            tau_rotor[i] += a * (tau_cmd[i] - tau_rotor[i])
            w[i] += (tau_rotor[i] / INERTIA_KG_M2[i] + disturbance[i]) * DT_INNER_S
        hist.append(tuple(w))
    return hist


@pytest.mark.parametrize("name", ["tc_eso", "proposed"])
def test_observer_rate_loop_outputs_zero_torque_at_zero_error(name):
    loop = make_rate_loop(name, CFG, INERTIA_KG_M2)
    assert isinstance(loop, ObserverRateLoop)
    for _ in range(50):
        tau = loop.update(ZERO3, ZERO3, DT_INNER_S)
        loop.applied(tau)
        assert tau == (0.0, 0.0, 0.0)
    # also when spinning at exactly the commanded rate, after a reset to that rate
    w = (0.3, -0.2, 0.1)
    loop.reset(w)
    tau = loop.update(w, w, DT_INNER_S)
    assert close(tau, ZERO3, 1e-15)


@pytest.mark.parametrize("motor_tau_s", [0.0, 0.03], ids=["no-lag", "motor-lag"])
@pytest.mark.parametrize("name", ["tc_eso", "proposed"])
def test_observer_rate_loop_estimates_and_cancels_constant_disturbance(name, motor_tau_s):
    # GIVEN a constant disturbance d_l = (5, -3, 2) rad/s^2 (e.g. a c.g. offset), rate
    # command zero, the observer told the motors' lag when there is one.
    d = (5.0, -3.0, 2.0)
    loop = make_rate_loop(name, CFG, INERTIA_KG_M2, motor_time_constant_s=motor_tau_s)
    hist = simulate_rate_loop(loop, d, 2.0, motor_tau_s=motor_tau_s)
    # THEN d_l_hat = d_l and the torque cancels it: tau = -J d = (-0.035, 0.0225, -0.027)
    # (ANESO's dead-zone leaves it creeping the last ~0.1 %)
    assert close(loop.disturbance_estimate_rad_s2, d, 0.02)
    assert close(loop.model_torque_n_m, tuple(-j * di for j, di in zip(INERTIA_KG_M2, d,
                                                                    strict=True)), 2e-4)
    # and the vehicle does not spin up: rates back to ~0 (a pure P rate loop without the
    # estimate would settle at d / k_w = (0.25, -0.15, 0.2) rad/s; an estimate off by
    # 0.005 rad/s^2 leaves 0.005 / 20 = 2.5e-4 rad/s)
    assert close(hist[-1], ZERO3, 1e-3)
    assert max(abs(c) for w in hist for c in w) < 0.3


def test_observer_rate_loop_tracks_rate_command():
    # GIVEN a roll-rate command of 1 rad/s with a constant disturbance; THEN it is
    # reached without steady error (k_w = 20 /s: 63 % in 50 ms, settled in 1 s).
    loop = make_rate_loop("proposed", CFG, INERTIA_KG_M2)
    hist = simulate_rate_loop(loop, (2.0, 0.0, 0.0), 1.0, rate_cmd=(1.0, 0.0, 0.0))
    assert close(hist[-1], (1.0, 0.0, 0.0), 1e-3)


def test_pid_rate_loop_integral_freezes_while_saturated():
    # GIVEN the PX4 rate PID (P 20, I 30 on roll), gyro held at 0, roll command 0.5 rad/s
    # (e = 0.5; D sees no gyro change, FF is 0): alpha_k = 20 * 0.5 + I_k with
    # I_{k+1} = I_k + 30 * 0.5 * 0.001 = I_k + 0.015, tau = J_xx alpha.
    loop = make_rate_loop("pid", CFG, INERTIA_KG_M2)
    assert isinstance(loop, PidRateLoop)
    assert loop.disturbance_estimate_rad_s2 is None
    cmd = (0.5, 0.0, 0.0)
    jx = INERTIA_KG_M2[0]
    pe = CFG.pid_rate.p_per_s[0] * 0.5  # 10 rad/s^2
    di = CFG.pid_rate.i_per_s2[0] * 0.5 * DT_INNER_S  # 0.015 rad/s^2 per tick
    t1 = loop.update(ZERO3, cmd, DT_INNER_S)  # I = 0 -> 0.015
    t2 = loop.update(ZERO3, cmd, DT_INNER_S)  # I = 0.015 -> 0.03
    assert t1[0] == pytest.approx(jx * pe, rel=1e-12)  # 0.007 * 10 = 0.07 N m
    assert t2[0] == pytest.approx(jx * (pe + di), rel=1e-12)
    # WHEN the allocation reports saturation, THEN the integral stays at 0.03
    loop.applied(t2, saturated=True)
    frozen = [loop.update(ZERO3, cmd, DT_INNER_S)[0] for _ in range(20)]
    assert frozen == pytest.approx([jx * (pe + 2 * di)] * 20, rel=1e-12)
    # WHEN it no longer saturates, THEN it integrates again
    loop.applied(ZERO3, saturated=False)
    t_a = loop.update(ZERO3, cmd, DT_INNER_S)[0]
    t_b = loop.update(ZERO3, cmd, DT_INNER_S)[0]
    assert t_a == pytest.approx(jx * (pe + 2 * di), rel=1e-12)
    assert t_b == pytest.approx(jx * (pe + 3 * di), rel=1e-12)


def test_pid_rate_loop_integral_is_clamped():
    # integral limit 60 rad/s^2 on roll: after long saturation-free windup, alpha <=
    # P e + 60
    loop = make_rate_loop("pid", CFG, INERTIA_KG_M2)
    cmd = (0.5, 0.0, 0.0)
    for _ in range(10000):
        tau = loop.update(ZERO3, cmd, DT_INNER_S)
    g = CFG.pid_rate
    assert tau[0] == pytest.approx(
        INERTIA_KG_M2[0] * (g.p_per_s[0] * 0.5 + g.integral_limit_rad_s2[0]), rel=1e-12)


# ==================================================================================
# translational.py / pid.py / cascade.py: the outer loops
# ==================================================================================


def make(name):
    return make_position_controller(name, CFG, MASS_KG, THRUST_MODEL)


@pytest.mark.parametrize("name", ["pid", "tc_eso", "proposed"])
def test_hover_at_reference_commands_weight_and_no_rates(name):
    # GIVEN the vehicle exactly at the reference, level, at rest, 20 ticks at 250 Hz.
    # Tracking: the observer input -f/m z_B + g e3 = -g + g = 0 keeps d_f_hat = 0, a_d = 0,
    # so f_d z_Bd = m g e3 (26). PID: acc = 0 -> thrust/m = g straight up.
    ctrl = make(name)
    ref = Reference(0.0, (0.0, 0.0, -5.0))
    for k in range(20):
        sp = ctrl.update(hover_state(k * DT_OUTER_S, (0.0, 0.0, -5.0)), ref, DT_OUTER_S)
    # THEN thrust = m g = 11.768 N, u = u_h = 0.4436, no rates, level q_d
    assert sp.thrust_n == pytest.approx(WEIGHT_N, rel=1e-12)
    assert sp.thrust_normalized == pytest.approx(HOVER_U, abs=1e-12)
    assert close(sp.body_rates_rad_s, ZERO3, 1e-12)
    assert q_close_up_to_sign(sp.attitude_q, IDENTITY_Q, 1e-12)
    assert close(sp.accel_cmd_m_s2, ZERO3, 1e-12)
    if name == "pid":
        assert sp.disturbance_force_n is None
    else:
        assert isinstance(sp.disturbance_force_n, tuple) and len(sp.disturbance_force_n) == 3
        assert close(sp.disturbance_force_n, ZERO3, 1e-12)


NORTH_ERROR_M = 0.5


def expected_north_response(name):
    """(commanded acceleration north, rate gain, tilt limit) for NORTH_ERROR_M at rest."""
    if name == "pid":
        p = CFG.pid
        # v_sp = MPC_XY_P e, acc = MPC_XY_VEL_P v_sp; PX4's rate = 2 q_e MC_PITCH_P
        accel = p.vel_p_per_s[0] * p.pos_p_per_s[0] * NORTH_ERROR_M
        return accel, 2.0 * p.att_p_per_s[1], p.max_tilt_rad
    # a_d = k_eta e (25); w = (k_qt / k_w) q_et (35)
    return CFG.tracking.k_eta_per_s2[0] * NORTH_ERROR_M, K_PITCH, CFG.tracking.max_tilt_rad


@pytest.mark.parametrize("name", ["pid", "tc_eso", "proposed"])
def test_position_error_north_pitches_nose_down(name):
    # GIVEN the vehicle 0.5 m south of the reference, level, at rest (first tick).
    # Tracking, e.g. k_eta = 9: a_d = 4.5 m/s^2 north, z_Bd ~ (-4.5 m, 0, m g) (26):
    # tilt atan(4.5 / 9.807) = 24.6 deg nose down; q_e = q_d = pitch(-24.6 deg),
    # q_et_y = -sin(12.3 deg) = -0.213, w_y = 13 * -0.213 = -2.77 rad/s.
    # PID: acc = 4 * 1.5 * 0.5 = 3 m/s^2 north, tilt atan(3 / 9.807) = 17.0 deg,
    # w_y = -2 * 6.5 * sin(8.5 deg) = -1.92 rad/s. Rates clip at 400 deg/s = 6.98 rad/s.
    accel, k_rate, max_tilt = expected_north_response(name)
    tilt = math.atan(accel / G_M_S2)
    assert tilt < max_tilt  # the worked case is inside the tilt limit
    ctrl = make(name)
    sp = ctrl.update(hover_state(), Reference(0.0, (NORTH_ERROR_M, 0.0, 0.0)), DT_OUTER_S)
    roll, pitch, yaw = q_to_euler(sp.attitude_q)
    # THEN the target is pitched nose down by the worked angle, heading kept
    assert pitch == pytest.approx(-tilt, abs=1e-9)
    assert abs(roll) <= 1e-12 and abs(yaw) <= 1e-12
    assert q_rotate(sp.attitude_q, (1.0, 0.0, 0.0))[2] > 0.0  # nose below the horizon
    # and the rate command is a negative pitch rate of the worked size
    wx, wy, wz = sp.body_rates_rad_s
    lim = (CFG.pid.max_rate_rad_s if name == "pid" else ATT.max_rate_rad_s)[1]
    assert wy == pytest.approx(max(-lim, -k_rate * math.sin(0.5 * tilt)), rel=1e-9)
    assert wy < 0.0
    assert abs(wx) <= 1e-12 and abs(wz) <= 1e-12
    # more thrust than hover, to hold altitude while tilted: m g / cos(tilt)
    # (e.g. tracking with k_eta = 9: 1.2 sqrt(4.5^2 + 9.807^2) = 12.95 N)
    assert sp.thrust_n == pytest.approx(WEIGHT_N / math.cos(tilt), rel=1e-9)
    assert sp.accel_cmd_m_s2 == pytest.approx((accel, 0.0, 0.0), abs=1e-12)


@SLOW_PROPERTY
@given(
    name=st.sampled_from(["pid", "tc_eso", "proposed"]),
    q=unit_quaternions(),
    err=vectors(2.0),
    yaw=st.floats(-math.pi, math.pi),
)
def test_position_controllers_invariant_to_state_quaternion_sign(name, q, err, yaw):
    assume(q_body_z(q)[2] > 0.2)  # right side up: flight, not tumbling
    ref = Reference(0.0, err, yaw_rad=yaw, jerk_m_s3=(1.0, -0.5, 0.2))
    a = make(name).update(hover_state(q=q), ref, DT_OUTER_S)
    # an error of exactly 180 deg is a tie: either way round is a shortest path
    assume(abs(q_mul(q_conj(q), a.attitude_q)[0]) > 1e-3)
    b = make(name).update(hover_state(q=neg(q)), ref, DT_OUTER_S)
    assert close(a.body_rates_rad_s, b.body_rates_rad_s, 1e-9)
    assert a.thrust_n == pytest.approx(b.thrust_n, rel=1e-12)


def test_tracking_observer_estimates_a_constant_force():
    # GIVEN a 1.5 N force east acting on a hovering vehicle that the controller cannot
    # see directly: the measured velocity drifts east. WHEN the observer runs with the
    # vehicle kept level at the reference (a kinematic plant driven by the residual
    # force, as seen by (24): v' = -f/m z_B + g e3 + d_f/m), THEN d_f_hat -> (0, 1.5, 0).
    ctrl = make("proposed")
    ref = Reference(0.0, ZERO3)
    v = [0.0, 0.0, 0.0]
    d_f = (0.0, 1.5, 0.0)
    for k in range(500):
        sp = ctrl.update(VehicleState(k * DT_OUTER_S, ZERO3, tuple(v), ZERO3, IDENTITY_Q,
                                      ZERO3), ref, DT_OUTER_S)
        # the thrust was applied along the (level) body axis; the rest is d_f
        for i in range(3):
            v[i] += (-sp.thrust_n / MASS_KG * (1.0 if i == 2 else 0.0)
                     + (G_M_S2 if i == 2 else 0.0) + d_f[i] / MASS_KG) * DT_OUTER_S
    assert close(sp.disturbance_force_n, d_f, 0.02)
    # and the thrust vector leans west against it: z_Bd has a positive east component
    # (f z_Bd = m (g e3 - a_d) + d_f_hat), i.e. the thrust -z_Bd points west
    assert q_body_z(sp.attitude_q)[1] > 0.0


def test_cascade_controllers_differ_only_in_observer():
    tc, prop, pid = make("tc_eso"), make("proposed"), make("pid")
    assert isinstance(tc, TrackingController) and isinstance(prop, TrackingController)
    assert isinstance(pid, PidPositionController)
    # same tracking and attitude gains, same observer bandwidth (k3, k4)
    assert tc.gains == prop.gains == CFG.tracking
    assert tc.att == prop.att == CFG.attitude
    assert tc.observer.gains.adaptive is False
    assert prop.observer.gains.adaptive is True
    assert tc.observer.gains.bandwidth_rad_s == prop.observer.gains.bandwidth_rad_s
    assert (tc.observer.k1, tc.observer.k2) == (prop.observer.k1, prop.observer.k2)
    # inner loops likewise
    rtc, rprop = make_rate_loop("tc_eso", CFG, INERTIA_KG_M2), make_rate_loop(
        "proposed", CFG, INERTIA_KG_M2)
    assert rtc.observer.gains.adaptive is False and rprop.observer.gains.adaptive is True
    assert (rtc.observer.k1, rtc.observer.k2) == (rprop.observer.k1, rprop.observer.k2)
    assert rtc.k_w == rprop.k_w == CFG.attitude.k_w_per_s
    # with no noise and nothing for the observers to see (at the reference, thrust m g;
    # heading and jerk only shape q_d and w_r), the two are indistinguishable
    ref = Reference(0.0, ZERO3, jerk_m_s3=(1.0, -0.5, 0.2), yaw_rad=0.2, yaw_rate_rad_s=0.3)
    for k in range(5):
        s = hover_state(k * DT_OUTER_S)
        assert tc.update(s, ref, DT_OUTER_S).body_rates_rad_s == pytest.approx(
            prop.update(s, ref, DT_OUTER_S).body_rates_rad_s, abs=1e-9)


def test_unknown_controller_name_rejected():
    with pytest.raises(ValueError, match="unknown controller"):
        make("lqr")
    with pytest.raises(ValueError, match="unknown controller"):
        make_rate_loop("lqr", CFG, INERTIA_KG_M2)


def test_limit_thrust_vector_worked():
    # GIVEN (20, 0, 10) N and a 45 deg limit: the vertical 10 N is kept and the
    # horizontal shortened to 10 tan 45 = 10 N: f = 14.14 N along (0.707, 0, 0.707).
    f, zx, zy, zz = limit_thrust_vector(20.0, 0.0, 10.0, math.radians(45.0), 1.0, 30.0)
    assert f == pytest.approx(math.sqrt(200.0))
    assert (zx, zy, zz) == pytest.approx((math.sqrt(0.5), 0.0, math.sqrt(0.5)))
    # within the tilt limit nothing changes but the magnitude clamp
    f, *z = limit_thrust_vector(3.0, 4.0, 12.0, math.radians(45.0), 1.0, 10.0)
    assert f == 10.0 and z == pytest.approx([3 / 13, 4 / 13, 12 / 13])
    f, *z = limit_thrust_vector(0.0, 0.0, 0.5, math.radians(45.0), 1.0, 10.0)
    assert f == 1.0 and z == pytest.approx([0.0, 0.0, 1.0])
    # a demand to accelerate down faster than g (tz < 0): least thrust; the axis stays
    # vertical without a horizontal demand and goes to the tilt limit with one
    f, *z = limit_thrust_vector(0.0, 0.0, -5.0, math.radians(45.0), 1.0, 10.0)
    assert f == 1.0 and z == pytest.approx([0.0, 0.0, 1.0])
    f, *z = limit_thrust_vector(2.0, 0.0, -5.0, math.radians(45.0), 1.0, 10.0)
    assert f == 1.0 and math.acos(z[2]) == pytest.approx(math.radians(45.0))


@pytest.mark.parametrize("name", ["proposed", "pid"])
def test_zero_min_thrust_fraction_with_fast_descent_demand(name):
    # GIVEN min_thrust_fraction = 0 (allowed: 0 .. 1) and the reference 5 m below a
    # vehicle at rest: tracking a_d,z = k_eta,z * 5 = 80 m/s^2 > g, PID acc_z =
    # 6 * 1.5 * 5 = 45 m/s^2 > g, so the thrust vector (26) has no downward component.
    # (Regression: limit_thrust_vector divided by f = 0, the PID by f_per_m = 0.)
    cfg = load_controller_config(
        {"tracking": {"min_thrust_fraction": 0.0}, "pid": {"min_thrust_fraction": 0.0}},
        "p.toml")
    ctrl = make_position_controller(name, cfg, MASS_KG, THRUST_MODEL)
    sp = ctrl.update(hover_state(), Reference(0.0, (0.0, 0.0, 5.0)), DT_OUTER_S)
    # THEN (about) the lowest allowed thrust, 0, is commanded, with a finite, level
    # attitude and no rates
    assert 0.0 <= sp.thrust_normalized <= 1e-4
    assert sp.thrust_n <= 1e-3
    assert all(math.isfinite(c) for c in (*sp.body_rates_rad_s, *sp.attitude_q))
    assert tilt_angle_rad(sp.attitude_q) <= 1e-9
    assert close(sp.body_rates_rad_s, ZERO3, 1e-9)


def test_tilt_limited_for_huge_position_error():
    # GIVEN a 100 m error north: a_d = 900 m/s^2 would tilt 89 deg; (26) is limited to
    # max_tilt = 70 deg (and PID's to MPC_TILTMAX_AIR = 70 deg).
    for name, limit in (("proposed", CFG.tracking.max_tilt_rad), ("pid", CFG.pid.max_tilt_rad)):
        sp = make(name).update(hover_state(), Reference(0.0, (100.0, 0.0, 0.0)), DT_OUTER_S)
        assert tilt_angle_rad(sp.attitude_q) == pytest.approx(limit, abs=1e-9)
        assert 0.0 <= sp.thrust_normalized <= 1.0


# ==================================================================================
# controller_config.py
# ==================================================================================


def test_default_controller_config_loads():
    # GIVEN the shipped file; THEN every value arrives, _deg keys converted to radians
    cfg = load_controller_config()
    with open(DEFAULT_PATH, "rb") as f:
        doc = tomllib.load(f)
    t, a, p = doc["tracking"], doc["attitude"], doc["pid"]
    assert cfg.tracking.k_eta_per_s2 == tuple(t["k_eta_per_s2"])
    assert cfg.tracking.k_v_per_s == tuple(t["k_v_per_s"])
    assert cfg.tracking.max_tilt_rad == pytest.approx(math.radians(t["max_tilt_deg"]))
    assert cfg.attitude.k_w_per_s == tuple(a["k_w_per_s"])
    assert cfg.attitude.k_qt_rad_s2 == a["k_qt_rad_s2"]
    assert cfg.attitude.max_rate_rad_s == pytest.approx(
        tuple(map(math.radians, a["max_rate_deg_s"])))
    assert cfg.pid.max_tilt_rad == pytest.approx(math.radians(p["max_tilt_deg"]))
    assert cfg.pid_rate.p_per_s == tuple(p["rate"]["p_per_s"])
    for gains, table in ((cfg.observer_translational, doc["observer"]["translational"]),
                         (cfg.observer_rotational, doc["observer"]["rotational"])):
        assert gains.bandwidth_rad_s == table["bandwidth_rad_s"]
        assert gains.theta_d_per_s == table["theta_d_per_s"]
        # both load as ANESO; tc_eso derives its ESO with .linear()
        assert gains.adaptive is True
    # every value is a float (TOML integers are accepted and converted)
    assert all(isinstance(c, float) for c in (*cfg.tracking.k_eta_per_s2,
                                              cfg.attitude.k_qt_rad_s2))


def test_override_is_merged_and_does_not_leak():
    cfg = load_controller_config({"tracking": {"k_a": [0.0, 0.0, 0.0]}}, "p.toml")
    assert cfg.tracking.k_a == (0.0, 0.0, 0.0)
    assert cfg.tracking.k_eta_per_s2 == CFG.tracking.k_eta_per_s2
    assert load_controller_config() == CFG


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"tracking": {"max_tilt_deg": 95.0}}, "tracking.max_tilt_deg"),
        ({"tracking": {"k_eta_per_s2": [9.0, -1.0, 9.0]}}, "tracking.k_eta_per_s2"),
        ({"attitude": {"k_w_per_s": [0.0, 20.0, 10.0]}}, "attitude.k_w_per_s"),
        ({"observer": {"rotational": {"bandwidth_rad_s": 0.0}}},
         "observer.rotational.bandwidth_rad_s"),
        ({"pid": {"rate": {"p_per_s": [2000.0, 20.0, 10.0]}}}, "pid.rate.p_per_s"),
    ],
)
def test_out_of_range_override_names_file_and_key(overrides, key):
    with pytest.raises(ConfigError) as info:
        load_controller_config(overrides, "profiles/fast.toml")
    err = info.value
    assert err.file == "profiles/fast.toml"
    assert err.key == f"controller.{key}"
    assert str(err).startswith("profiles/fast.toml: ")
    assert f"controller.{key}" in str(err)
    assert "out of range" in str(err)


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"tracking": {"k_etaa_per_s2": [1.0, 1.0, 1.0]}}, "tracking.k_etaa_per_s2"),
        ({"trackin": {"k_a": [0.0, 0.0, 0.0]}}, "trackin"),
        ({"observer": {"rotational": {"gain": 1.0}}}, "observer.rotational.gain"),
    ],
)
def test_unknown_override_key_names_file_and_key(overrides, key):
    with pytest.raises(ConfigError) as info:
        load_controller_config(overrides, "profiles/fast.toml")
    err = info.value
    assert err.file == "profiles/fast.toml"
    assert err.key == f"controller.{key}"
    assert f"unknown key 'controller.{key}'" in str(err)


def test_wrong_kind_override_names_file_and_key():
    with pytest.raises(ConfigError) as info:
        load_controller_config({"tracking": {"accel_lpf_hz": "fast"}}, "p.toml")
    assert info.value.key == "controller.tracking.accel_lpf_hz"
    assert "must be a number" in str(info.value)


# -- the velocity flown: consistent with the position (offboard.control.velocity_blend) --

def _blend_run(k: float, bias: float, seconds: float, dt: float = 0.004):
    from offboard.control.velocity_blend import ConsistentVelocity

    blend = ConsistentVelocity(k)
    out = None
    for i in range(int(seconds / dt) + 1):
        t = i * dt
        # GIVEN a vehicle at 7 m/s north whose reported velocity reads `bias` m/s too high
        #       (an estimator whose velocity and position disagree)
        state = VehicleState(t, (7.0 * t, 0.0, -10.0), (7.0 + bias, 0.0, 0.0), (0.0, 0.0, 0.0),
                             (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        out = blend.apply(state, dt)
    return out


def test_velocity_blend_removes_a_velocity_bias_below_its_crossover():
    # WHEN filtered at k = 4 rad/s for 3 s (12 time constants)
    out = _blend_run(4.0, 0.3, 3.0)
    # THEN the velocity flown is the position's rate, 7 m/s (the bias decays as
    # exp(-k t): 0.3 exp(-12) = 2e-6 m/s; forward Euler at k dt = 0.016 likewise)
    assert out.velocity_m_s[0] == pytest.approx(7.0, abs=1e-4)
    assert out.position_m == (21.0, 0.0, -10.0)  # the position is never changed


def test_velocity_blend_passes_fast_velocity_changes_through():
    # GIVEN k = 4 rad/s, one step of 4 ms after the start: the measured velocity jumps
    #       by 1 m/s (above the crossover) while the position has not moved yet
    from offboard.control.velocity_blend import ConsistentVelocity

    blend = ConsistentVelocity(4.0)
    rest = VehicleState(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                        (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    blend.apply(rest, 0.004)
    moving = dataclasses.replace(rest, t_s=0.004, velocity_m_s=(1.0, 0.0, 0.0))
    # THEN the jump is flown at once: v = 1 + k (p - p_c) with p = p_c = 0
    assert blend.apply(moving, 0.004).velocity_m_s == (1.0, 0.0, 0.0)
    # AND k = 0 passes every state through unchanged
    assert ConsistentVelocity(0.0).apply(moving, 0.004) is moving


def test_velocity_blend_keeps_position_noise_out_of_the_velocity():
    # GIVEN a vehicle at rest, its reported velocity exact (0) and its position with white
    #       noise of 2 cm per sample at 250 Hz
    from offboard.control.velocity_blend import ConsistentVelocity

    k, dt, sigma = 4.0, 0.004, 0.02
    blend = ConsistentVelocity(k)
    rng = random.Random(3)
    out = []
    for i in range(25000):
        p = (rng.gauss(0.0, sigma), 0.0, -10.0)
        st = VehicleState(i * dt, p, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                          (0.0, 0.0, 0.0))
        out.append(blend.apply(st, dt).velocity_m_s[0])
    std = statistics.pstdev(out[2500:])
    # THEN the noise reaches the velocity only through the bias estimate: its transfer
    # k^2 s / (s + k)^2 has a noise gain of sqrt(k^3 / 4) on white noise of density
    # sigma^2 dt, so std = sigma sqrt(dt k^3 / 4) = 5.1 mm/s (a first-order blend,
    # v + k e, would pass k sigma = 80 mm/s)
    assert std < 2 * sigma * math.sqrt(dt * k**3 / 4), std
