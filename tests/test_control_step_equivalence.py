"""The per-tick fast paths of ``offboard.control`` against values derived independently.

The observer's single-step path (``n = 1``, every loop's own rate) is checked against (10)
worked by hand and, bit for bit, against its own sub-stepping (two half steps are the
sub-stepped step, by the discretisation in ``aneso``'s docstring); the thrust model's
derived maximum and the rate loop's motor-lag factor against their formulas.
"""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

from offboard.control.aneso import Aneso3, ObserverGains
from offboard.control.rate_loop import ObserverRateLoop
from offboard.control.thrust_model import G_M_S2, ThrustModel

# w0 = 10 rad/s, b = 1: k1 = 2 w0 = 20 /s, k2 = w0^2 / b = 100 /s^2; dt = 0.04 s gives
# dt k1 = 0.8, one Euler step (n = 1) of h = 0.04 s.
GAINS = ObserverGains(10.0, adaptive=True, lambda_s_per_s=10.0, theta_s_per_s=30.0,
                      lambda_d_per_s=5.0, theta_d_per_s=5.0, s0=0.5, d0=0.1)
H_S = 0.04


def test_aneso_single_step_is_eq_10_worked_by_hand():
    # GIVEN z1 = 0, z2 = (1, -1, 2), levels s = 0.5, d = 0.1, known dynamics u = (1, 2, 3)
    # and y = (0.05, 0.3, -2): errors e = y - z1 = (0.05, 0.3, -2), |e| = (0.05, 0.3, 2).
    obs = Aneso3(GAINS, input_gain=1.0)
    obs.reset((0.0, 0.0, 0.0), (1.0, -1.0, 2.0))
    z2 = obs.update((0.05, 0.3, -2.0), (1.0, 2.0, 3.0), H_S)
    # THEN sat_s(dz_d(e)): axis 0 inside the dead-zone (0.05 < d) -> 0; axis 1 beyond it,
    # below s: 0.3 - 0.1 = 0.2; axis 2 clipped at s with e's sign: -0.5.
    # z1 += h (u + b z2 + k1 phi) = 0.04 (1 + 1 + 0, 2 - 1 + 4, 3 + 2 - 10) = (0.08, 0.2, -0.2)
    # z2 += h k2 phi = 4 phi: (1, -1 + 0.8, 2 - 2) = (1, -0.2, 0)
    assert z2 == pytest.approx((1.0, -0.2, 0.0), rel=1e-12, abs=1e-12)
    assert obs.z1 == pytest.approx([0.08, 0.2, -0.2], rel=1e-12)
    # the levels, exact first-order filters of |e| over h:
    # s = e^-0.4 s + 3 (1 - e^-0.4) |e|,  d = e^-0.2 d + (1 - e^-0.2) |e|
    a_s, a_d = math.exp(-10.0 * H_S), math.exp(-5.0 * H_S)
    ae = (0.05, 0.3, 2.0)
    assert obs.s == pytest.approx([a_s * 0.5 + 3.0 * (1.0 - a_s) * x for x in ae], rel=1e-12)
    assert obs.d == pytest.approx([a_d * 0.1 + (1.0 - a_d) * x for x in ae], rel=1e-12)


def test_linear_eso_single_step_is_the_unclipped_correction():
    # GIVEN the same state, the linear ESO: phi = e = (0.05, 0.3, -2)
    obs = Aneso3(GAINS.linear(), input_gain=1.0)
    obs.reset((0.0, 0.0, 0.0), (1.0, -1.0, 2.0))
    z2 = obs.update((0.05, 0.3, -2.0), (1.0, 2.0, 3.0), H_S)
    # THEN z2 += 4 e = (1.2, 0.2, -6); z1 += 0.04 (1 + 1 + 1, 2 - 1 + 6, 3 + 2 - 40)
    assert z2 == pytest.approx((1.2, 0.2, -6.0), rel=1e-12)
    assert obs.z1 == pytest.approx([0.12, 0.28, -1.4], rel=1e-12)


@pytest.mark.parametrize("adaptive", [True, False], ids=["aneso", "eso"])
def test_single_steps_are_bit_identical_to_the_sub_stepped_update(adaptive):
    # GIVEN two observers on the same inputs: A updated every 2h = 0.1 s (dt k1 = 2: two
    # sub-steps of h, y interpolated to the middle one), B every h = 0.05 s (one step
    # each, n = 1) with y at the same middle point, y0 + (y - y0) / 2, then at y.
    gains = dataclasses.replace(GAINS, adaptive=adaptive)
    a, b = Aneso3(gains, 1.0 / 1.2), Aneso3(gains, 1.0 / 1.2)
    rng = random.Random(7)
    y_prev = (0.0, 0.0, 0.0)
    dt_s = 0.1
    for _ in range(200):
        y = tuple(rng.gauss(0.0, 1.0) for _ in range(3))
        u = tuple(rng.gauss(0.0, 5.0) for _ in range(3))
        za = a.update(y, u, dt_s)
        mid = tuple(y0 + (yi - y0) / 2 for y0, yi in zip(y_prev, y, strict=True))
        b.update(mid, u, dt_s / 2)
        zb = b.update(y, u, dt_s / 2)
        y_prev = y
        # THEN every state is the same float, step after step
        assert za == zb
        assert (a.z1, a.z2, a.s, a.d) == (b.z1, b.z2, b.s, b.d)


def test_thrust_model_maximum_is_derived_not_a_parameter():
    # GIVEN m = 1.2 kg, u_h = 0.3: T(1) = m g / u_h = 39.2266 N
    tm = ThrustModel(1.2, 0.3)
    assert tm.max_thrust_n == 1.2 * G_M_S2 / 0.3
    assert tm.to_newtons(0.3) == pytest.approx(1.2 * G_M_S2, rel=1e-12)
    # THEN it is not a constructor argument, and equality, hash and repr are those of
    # (mass_kg, hover_thrust) alone
    assert tm == ThrustModel(1.2, 0.3) and hash(tm) == hash(ThrustModel(1.2, 0.3))
    assert repr(tm) == "ThrustModel(mass_kg=1.2, hover_thrust=0.3)"
    with pytest.raises(TypeError):
        ThrustModel(1.2, 0.3, 50.0)  # type: ignore[call-arg]
    with pytest.raises(dataclasses.FrozenInstanceError):
        tm.max_thrust_n = 50.0  # type: ignore[misc]
    # and a changed hover thrust changes it
    assert dataclasses.replace(tm, hover_thrust=0.4).max_thrust_n == 1.2 * G_M_S2 / 0.4


def test_rate_loop_motor_lag_follows_dt_and_time_constant():
    # GIVEN the rotors' torque modelled as a first-order lag of time constant T: after one
    # update of dt from rest toward an applied torque tau, the model torque is
    # (1 - exp(-dt / T)) tau.
    loop = ObserverRateLoop((0.01, 0.01, 0.02), (20.0, 20.0, 10.0), ObserverGains(60.0),
                            motor_time_constant_s=0.03)
    tau = (0.2, -0.1, 0.05)
    expected = 0.0
    for dt_s, t_s in ((0.001, 0.03), (0.001, 0.03), (0.002, 0.03), (0.002, 0.05)):
        loop.motor_tau_s = t_s
        loop.applied(tau)
        loop.update((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), dt_s)
        a = 1.0 - math.exp(-dt_s / t_s)
        expected += a * (1.0 - expected)  # the fraction of tau reached
        # THEN the lag factor is recomputed whenever dt or T changes
        assert loop.model_torque_n_m == pytest.approx(tuple(expected * c for c in tau),
                                                      rel=1e-12)
