"""``tools/px4_autotune.py``: its pure parts (no PX4 needed): the fits of the rate
response, the step metrics, and what it reads from and writes for PX4's autotune."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from tools.px4_autotune import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_FAILED,
    MAV_RESULT_IN_PROGRESS,
    autotune_phase,
    damping_from_overshoot,
    doublet_program,
    fit_delay_lag,
    fit_delay_second_order,
    gains_toml,
    normalized_step,
    parse_listener,
    saturation,
    second_order_frequency,
    second_order_grid,
    setpoint_round_trip,
    standard_form,
    step_metrics,
    step_of_second_order,
    verification_problems,
)


def _program_setpoints(dt_s: float = 0.004, repeats: int = 1, jitter_s: float = 0.0, seed=0):
    """The tool's roll program as held setpoints at ~250 Hz (optionally jittered)."""
    program, length = doublet_program(1.0, repeats)
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.full(int(length / dt_s), dt_s) + rng.normal(0.0, jitter_s,
                                                                 int(length / dt_s)))
    v = np.array([next((x for d in program if (x := d.value(ti)) is not None), 0.0)
                  for ti in t])
    return program, t, v


def _response(t_sp, v_sp, y_t, delay_s, model):
    """A model's response to the held setpoints, on a 0.1 ms grid, sampled at y_t."""
    grid = np.arange(t_sp[0], t_sp[-1], 1e-4)
    idx = np.clip(np.searchsorted(t_sp, grid - delay_s, side="right") - 1, 0, None)
    return np.interp(y_t, grid, model(v_sp[idx], 1e-4))


def _first_order(tau_s):
    def run(u, dt):
        a = math.exp(-dt / tau_s)
        x = np.empty(len(u))
        x[0] = u[0]
        for n in range(1, len(u)):
            x[n] = a * x[n - 1] + (1 - a) * u[n - 1]
        return x
    return run


def test_fit_delay_lag_recovers_a_known_delay_and_lag():
    # GIVEN the program's setpoints (jittered 250 Hz) and a rate that follows them
    #       47 ms late through a 21 ms first-order lag, sampled at 250 Hz off the
    #       setpoints' phase, with 0.01 rad/s of noise
    _, t_sp, v_sp = _program_setpoints(jitter_s=3e-4)
    y_t = np.arange(t_sp[0], t_sp[-1], 0.004) + 0.0013
    y = _response(t_sp, v_sp, y_t, 0.047, _first_order(0.021))
    y_noisy = y + np.random.default_rng(1).normal(0.0, 0.01, len(y))
    # WHEN fitted with unit gain, and with a free gain to 1.2 times the rate
    fit = fit_delay_lag(t_sp, v_sp, y_t, y_noisy)
    fit_k = fit_delay_lag(t_sp, v_sp, y_t, 1.2 * y_noisy, free_gain=True)
    # THEN both come back to the grid's resolution (0.5 ms), the gain too
    assert fit.delay_s == pytest.approx(0.047, abs=1e-3)
    assert fit.tau_s == pytest.approx(0.021, abs=1e-3)
    assert fit.gain == 1.0 and fit.r2 > 0.99
    assert fit.lag_s == pytest.approx(0.068, abs=1.5e-3)
    assert fit.rise_s == pytest.approx(0.021 * math.log(9), abs=3e-3)
    assert (fit_k.delay_s, fit_k.tau_s) == pytest.approx((0.047, 0.021), abs=1e-3)
    assert fit_k.gain == pytest.approx(1.2, rel=0.01)


def test_second_order_grid_and_its_step_match_the_textbook():
    # GIVEN a unit step into wn^2 / (s^2 + 2 zeta wn s + wn^2)
    # THEN the overshoot is exp(-pi zeta / sqrt(1 - zeta^2)) and, critically damped, the
    #      10-90 % rise time is 3.358 / wn; the exact discretization at 0.5 ms agrees with
    #      the one at 0.1 ms
    for wn, zeta in ((20.0, 0.3), (30.0, 0.5), (50.0, 0.7)):
        rise, over = step_of_second_order(wn, zeta)
        assert over == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)),
                                     rel=1e-4)
    rise, over = step_of_second_order(30.0, 1.0)
    assert over == 0.0 and rise == pytest.approx(3.358 / 30.0, rel=1e-3)
    # AND the grid response is the analytic step response (the step held from sample 0)
    wn, zeta, dt = 24.0, 0.32, 5e-4
    u = np.concatenate([[0.0], np.ones(400)])
    y = second_order_grid(u, dt, np.array([wn]), np.array([zeta]))[0]
    t = dt * (np.arange(len(u)) - 1)
    wd = wn * math.sqrt(1 - zeta ** 2)
    exact = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                          * np.sin(wd * t))
    assert y[1:] == pytest.approx(exact[1:], abs=1e-12)


def test_fit_delay_second_order_recovers_damping_and_delay():
    # GIVEN a rate that follows the setpoints 7 ms late through a second-order lag of
    #       wn 24 rad/s, zeta 0.32 (what PX4's autotune at MC_AT_RISE_TIME 0.07 gave),
    #       with SIH-like noise (0.05 rad/s)
    _, t_sp, v_sp = _program_setpoints()
    y_t = np.arange(t_sp[0], t_sp[-1], 0.004)

    def model(u, dt):
        return second_order_grid(u, dt, np.array([24.0]), np.array([0.32]))[0]

    y = _response(t_sp, v_sp, y_t, 0.007, model)
    y = y + np.random.default_rng(2).normal(0.0, 0.05, len(y))
    # WHEN fitted
    f2 = fit_delay_second_order(t_sp, v_sp, y_t, y)
    # THEN its parameters and the step response they imply come back
    assert f2.delay_s == pytest.approx(0.007, abs=1.5e-3)
    assert f2.wn_rad_s == pytest.approx(24.0, rel=0.04)
    assert f2.zeta == pytest.approx(0.32, abs=0.03)
    assert f2.overshoot == pytest.approx(math.exp(-math.pi * 0.32 / math.sqrt(1 - 0.32 ** 2)),
                                         abs=0.04)


def test_step_metrics_of_a_delayed_first_order_step():
    # GIVEN y = 1 - exp(-(t - 20 ms) / 25 ms) after a step at t = 1 s, 250 Hz samples
    t = np.arange(0.9, 1.5, 0.004)
    y = np.where(t > 1.02, 1.0 - np.exp(-(t - 1.02) / 0.025), 0.0)
    # WHEN normalized over 0.3 s and measured
    m = step_metrics(normalized_step(t, y, 1.0, 0.0, 1.0, 0.3))
    # THEN t10 = 20 + 25 ln(10/9) ms, rise = 25 ln 9 ms (to the 4 ms sampling's linear
    #      interpolation), no overshoot, settled
    assert m.t10_s == pytest.approx(0.02 + 0.025 * math.log(10 / 9), abs=1.5e-3)
    assert m.rise_s == pytest.approx(0.025 * math.log(9), abs=2e-3)
    assert m.overshoot == 0.0 and m.late_error < 0.01
    # AND a step down (1 -> -1) reads the same once normalized
    m2 = step_metrics(normalized_step(t, 1.0 - 2.0 * y, 1.0, 1.0, -1.0, 0.3))
    assert m2.rise_s == pytest.approx(m.rise_s, abs=1e-9)
    assert damping_from_overshoot(0.0) == 1.0
    assert damping_from_overshoot(math.exp(-math.pi * 0.4 / math.sqrt(1 - 0.16))) == \
        pytest.approx(0.4)


def test_doublet_program_returns_to_level_and_does_not_overlap():
    # GIVEN the program of 3 short (1 rad/s, 0.15 s) and 3 long (0.8 rad/s, 0.3 s) doublets
    program, length = doublet_program(1.0, 3)
    # THEN each doublet integrates to no net angle, they follow each other with rests,
    #      and the program ends after the last rest
    assert len(program) == 6
    for d in program:
        t = np.arange(d.t_s - 0.1, d.end_s + 0.1, 1e-4)
        v = np.array([d.value(x) or 0.0 for x in t])
        assert np.sum(v) * 1e-4 == pytest.approx(0.0, abs=2e-4)
    assert all(b.t_s >= a.end_s + 1.0 - 1e-9 for a, b in zip(program, program[1:], strict=False))
    assert length == pytest.approx(program[-1].end_s + 1.0)
    assert {(d.amplitude_rad_s, d.half_s) for d in program} == {(1.0, 0.15), (0.8, 0.3)}


def test_autotune_phase_names_mavlink_receivers_progress():
    # mavlink_receiver.cpp, MAV_CMD_DO_AUTOTUNE_ENABLE: IN_PROGRESS with the state's
    # progress, ACCEPTED once complete, FAILED on failure
    assert autotune_phase(MAV_RESULT_IN_PROGRESS, 0) == "init"
    assert autotune_phase(MAV_RESULT_IN_PROGRESS, 20) == "roll"
    assert autotune_phase(MAV_RESULT_IN_PROGRESS, 60) == "yaw"
    assert autotune_phase(MAV_RESULT_IN_PROGRESS, 95) == "wait_for_disarm"
    assert autotune_phase(MAV_RESULT_ACCEPTED, 100) == "complete"
    assert autotune_phase(MAV_RESULT_FAILED, 0) == "fail"


def test_standard_form_inverts_px4s_save_gains_to_params():
    # GIVEN what saveGainsToParams writes for kc 0.27, ki 2.5 /s, kd 1 ms, att_p 3.5
    kc, ki, kd = 0.27, 2.5, 0.001
    gains = {}
    for axis in ("ROLL", "PITCH", "YAW"):
        gains |= {f"MC_{axis}RATE_P": kc, f"MC_{axis}RATE_I": kc * ki,
                  f"MC_{axis}RATE_D": kc * kd, f"MC_{axis}RATE_K": 1.0, f"MC_{axis}_P": 3.5}
    # THEN the standard form comes back per axis
    sf = standard_form(gains)
    assert sf["pitch"] == pytest.approx({"kc": kc, "ki": ki, "kd": kd, "att_p": 3.5})


def test_gains_toml_is_a_px4_params_table():
    gains = {"MC_ROLLRATE_P": 0.2684, "MC_ROLLRATE_I": 0.6728, "MC_ROLL_P": 3.557,
             "MC_PITCHRATE_D": math.nan, "NOT_A_GAIN": 1.0}
    text = gains_toml(gains, ["PX4 autotune, MC_AT_RISE_TIME 0.07 s"])
    assert text.startswith("# PX4 autotune")
    table = tomllib.loads(text)["px4_params"]
    assert table == {"MC_ROLLRATE_P": 0.2684, "MC_ROLLRATE_I": 0.6728, "MC_ROLL_P": 3.557}


def test_verification_problems_follow_are_gains_good():
    # mc_autotune_attitude_control.cpp areGainsGood: kc, ki, att_p > 0, kd >= 0;
    # kc < 0.5, ki < 10, kd < 0.1, att_p < 12. Measured on SIH at MC_AT_RISE_TIME 0.03:
    # roll kd -0.00106 (PX4 zeroes only kd in (-0.001, 0)) -> FAILED.
    good = {"kc": 0.3, "ki": 3.0, "kd": 0.0, "att_p": 3.0}
    assert verification_problems({"roll": good, "pitch": good}) == []
    bad = {"roll": good | {"kd": -0.00106}, "pitch": good | {"kc": 0.5, "ki": 0.0}}
    assert verification_problems(bad) == ["roll kd -0.00106 not >= 0", "pitch kc 0.5 not < 0.5",
                                          "pitch ki 0 not > 0"]


def test_parse_listener_reads_numbers_and_arrays():
    text = ("TOPIC: autotune_attitude_control_status\n"
            " autotune_attitude_control_status\n"
            "    timestamp: 961240000 (0.444000 seconds ago)\n"
            "    coeff: [-1.48037, 0.47577, 0.11116, 0.20573, 3.4e-02]\n"
            "    kc: 0.30630\n    kd: -0.00106\n    state: 5\n")
    assert parse_listener(text) == {"coeff": [-1.48037, 0.47577, 0.11116, 0.20573, 0.034],
                                    "kc": 0.3063, "kd": -0.00106, "state": 5.0}


def test_setpoint_round_trip_matches_echoes_by_value():
    # GIVEN setpoints answering samples at 1.000 and 1.004 s, echoed by PX4 when the
    #       newest sample the host had was 1.004 and 1.012 s
    sp = np.array([[1.000, 0.0, 0.1, -0.2, 0.0, 0.5], [1.004, 0.0, 0.3, 0.4, 0.0, 0.5]])
    echo = np.array([[1.004, 9.0, 0.1, -0.2], [1.012, 9.0, 0.3, 0.4], [1.02, 9.0, 7.0, 7.0]])
    assert setpoint_round_trip(sp, echo) == pytest.approx(0.006)
    assert math.isnan(setpoint_round_trip(sp, np.zeros((0, 4))))


def test_second_order_frequency_lag_and_saturation_count():
    # Low in frequency the lag is delay + 2 zeta / wn; the gain is 1
    g, lag = second_order_frequency(19.0, 0.7, 0.008, 0.01)
    assert g == pytest.approx(1.0, abs=1e-6) and lag == pytest.approx(0.008 + 1.4 / 19.0,
                                                                      rel=1e-4)
    # SERVO_OUTPUT_RAW rows (stamp, rx, PWM 1..4): one of four at PWM_MAX, one outside
    servo = np.array([[1.0, 0, 1500, 1500, 1500, 1500], [1.1, 0, 1999, 1500, 1500, 1500],
                      [1.2, 0, 1500, 1300, 1700, 1500], [1.3, 0, 1500, 1500, 1500, 1500],
                      [5.0, 0, 1000, 1000, 1000, 1000]])
    s = saturation(servo, 0.9, 1.35)
    assert s["fraction"] == 0.25 and s["upper_fraction"] == 0.25 and s["lower_fraction"] == 0
    assert (s["pwm_min"], s["pwm_max"]) == (1300, 1999)
