"""The track's speed against the drag (offboard/trajectory/slowed.py,
offboard/companion/drag.py): a slowed copy of a trajectory, the thrust it needs, and the
drag measured in the take-off transfer."""

from __future__ import annotations

import math

import pytest

from offboard.companion.app import fly
from offboard.companion.drag import MIN_SAMPLES, DragModel, TransferDrag, assumed_drag_n_s2_m2
from offboard.trajectory import Circle, Limits, check_feasibility
from offboard.trajectory.feasibility import G_M_S2
from offboard.trajectory.slowed import Slowed, ThrustEnvelope
from tests.plant_process import Plant, _run, assert_done

CIRCLE = Circle((0.0, 0.0, -10.0), 10.0, 9.9, ramp_s=3.0, cruise_s=4.0)  # about 1 g
LOOSE = Limits(max_speed_m_s=30.0, max_accel_m_s2=40.0, max_tilt_deg=85.0)
MASS_KG = 1.0


def test_a_slowed_trajectory_is_the_same_path_on_a_slower_clock():
    k = 2.0
    slow = Slowed(CIRCLE, k)
    assert slow.duration_s == pytest.approx(k * CIRCLE.duration_s)
    for t in (0.0, 1.3, 4.7, 8.0):
        a, b = CIRCLE.sample(t), slow.sample(k * t)
        assert b.position_m == pytest.approx(a.position_m)
        assert b.velocity_m_s == pytest.approx(tuple(x / k for x in a.velocity_m_s))
        assert b.acceleration_m_s2 == pytest.approx(tuple(x / k**2 for x in a.acceleration_m_s2))
        assert b.jerk_m_s3 == pytest.approx(tuple(x / k**3 for x in a.jerk_m_s3))
    with pytest.raises(ValueError, match="factor"):
        Slowed(CIRCLE, 0.9)


def _thrust_short(traj, available: float, c: float, k_lin: float) -> bool:
    """check_feasibility's own verdict on the thrust (the reference for the envelope)."""
    max_thrust = available * MASS_KG * G_M_S2
    problems = check_feasibility(traj, LOOSE, max_thrust, MASS_KG,
                                 drag_coefficient_n_s2_m2=c, linear_drag_n_s_m=k_lin)
    return any("thrust-to-weight" in p for p in problems)


@pytest.mark.parametrize(("c", "k_lin"), [(0.0, 0.0), (0.07, 0.0), (0.0, 1.0), (0.03, 0.5)])
def test_the_envelope_needs_the_thrust_check_feasibility_finds(c, k_lin):
    env = ThrustEnvelope(CIRCLE)
    for k in (1.0, 1.3):
        ratio, _ = env.peak_ratio(k, c / MASS_KG, k_lin / MASS_KG)
        slow = Slowed(CIRCLE, k) if k > 1 else CIRCLE
        # (the slowed copy is sampled every 10 ms of its own time, the envelope every 10 ms
        # of the base's: peaks a few 1e-4 apart)
        assert not _thrust_short(slow, ratio * (1 + 2e-3), c, k_lin)
        assert _thrust_short(slow, ratio * (1 - 2e-3), c, k_lin)


def test_the_least_slow_down_is_the_least_that_fits():
    env = ThrustEnvelope(CIRCLE)
    available = 1.84  # SIH's quad: 0.9 x 20 N / (1 kg g)
    c = 0.2  # 1 N s/m measured at 5 m/s, taken as quadratic
    k = env.least_slow_down(available, c / MASS_KG, 0.0, max_factor=2.0)
    assert k is not None and 1.0 < k < 2.0
    assert not _thrust_short(Slowed(CIRCLE, k), available, c, 0.0)
    assert _thrust_short(Slowed(CIRCLE, k - 0.02), available, c, 0.0)
    assert env.least_slow_down(available, 0.0, 0.0) == 1.0  # no drag: it fits as it is
    assert env.least_slow_down(1.05, c / MASS_KG, 0.0, max_factor=2.0) is None


def test_no_drag_given_assumes_a_conservative_one_for_the_mass():
    # ArduCopter SITL's 3 kg quad measured 27.8 N at 14.3 m/s: the assumption covers it
    assert assumed_drag_n_s2_m2(3.0) * 14.3**2 >= 0.95 * 27.8
    assert assumed_drag_n_s2_m2(1.0) == pytest.approx(0.07)


def _transfer(drag_n_of_speed, speeds):
    meter = TransferDrag(min_speed_m_s=3.0)
    for v in speeds:
        # the observer's lumped d_f opposes the velocity (heading north-east)
        d = drag_n_of_speed(v)
        u = (math.sqrt(0.5), math.sqrt(0.5), 0.0)
        meter.add((v * u[0], v * u[1], 0.3), (-d * u[0], -d * u[1], 0.1))
    return meter


def test_the_transfer_measures_the_drag_in_the_given_models_shape():
    speeds = [2.0] * 30 + [4.0 + 0.01 * i for i in range(100)]  # the 2 m/s ones left out
    meter = _transfer(lambda v: 1.0 * v, speeds)  # SIH: 1 N s/m
    assert len(meter) == 100
    given = DragModel(linear_n_s_m=0.5)
    m = meter.model(given)
    assert m.source == "measured"
    assert m.linear_n_s_m == pytest.approx(1.0) and m.quadratic_n_s2_m2 == 0.0
    # with no model given: quadratic, through the measured point
    q = meter.model(None)
    v = 4.495
    assert q.quadratic_n_s2_m2 * v * v == pytest.approx(1.0 * v, rel=0.01)
    assert _transfer(lambda v: v, [5.0] * (MIN_SAMPLES - 1)).model(None) is None


FAST_CIRCLE_NO_DRAG = """
[profile]
name = "sih_circle_1g_no_drag"
description = "SIH's quad on a 1 g circle (R 8 m, 8.86 m/s), its drag not given"
[trajectory]
type = "circle"
center_m = [0.0, 0.0, -5.0]
radius_m = 8.0
speed_m_s = 8.86
ramp_s = 3.0
cruise_s = 1.5
start_angle_deg = 0.0
direction = "ccw"
settle_s = 0.5
[airframe]
mass_kg = 1.0
[limits]
max_speed_m_s = 16.0
max_accel_m_s2 = 22.0
max_tilt_deg = 70.0
"""


def test_without_an_observer_the_assumed_drag_stands(tmp_path):
    # GIVEN the PID cascade, which has no disturbance observer, on that circle at 0.25 g
    #       (4.43 m/s: the drag it does not know, 4.4 N on 1 kg, lags it 0.68 m at most; at 0.5 g
    #       a loaded run reached the envelope guard's 3 m, at 1 g every run does)
    plant = Plant("px4", tmp_path, ("--vehicle", "px4_sih_quadx"))
    plant.profile.write_text(FAST_CIRCLE_NO_DRAG.replace("speed_m_s = 8.86", "speed_m_s = 4.43"))
    try:
        s = _run(fly(plant.args(controller="pid"), log=plant.log), timeout_s=120.0)
    finally:
        plant.stop()
    # THEN nothing is measured in the transfer (and nothing fails in the receive path for
    #      it: a PID tick carries no d_f), the track is checked with the assumed drag, and
    #      flown at full speed as that allows
    assert_done(s)
    assert s["drag"].startswith("assumed drag"), s["drag"]
    assert s["track_speed_factor"] == 1.0


def test_a_drag_nobody_gave_is_measured_in_the_transfer_and_the_track_slowed_to_fit(tmp_path):
    # GIVEN the plant's model of PX4 SIH's quad (1 kg, 20 N, linear drag 1 N s/m:
    #       sitl_plant/vehicles/px4_sih_quadx.toml) and a 1 g circle whose profile gives the
    #       mass but no drag: at full speed the true drag (8.9 N) leaves it feasible, the
    #       drag measured at the transfer's ~4-5 m/s and taken as quadratic does not
    plant = Plant("px4", tmp_path, ("--vehicle", "px4_sih_quadx"))
    plant.profile.write_text(FAST_CIRCLE_NO_DRAG)
    try:
        s = _run(fly(plant.args(), log=plant.log), timeout_s=120.0)
    finally:
        plant.stop()
    # THEN CHECKS assumed a conservative drag (and let the track fit at full speed), the
    #      take-off transfer measured the drag, the track was flown slower along the same
    #      circle, and the flight completed
    assert_done(s)
    assert plant.saw("feasibility: assumed drag 0.07 N s^2/m^2"), plant.lines
    assert plant.saw("the track fits at full speed; re-checked with the drag measured")
    said = next(line for line in plant.lines if "x slower (same path)" in line)
    assert "measured drag" in said and "taken as quadratic" in said, said
    assert 1.05 < s["track_speed_factor"] < 1.5, s["track_speed_factor"]
    # the measurement is the plant's true drag, 1 N s/m x the transfer's speed (+-30 %)
    detail = s["drag"].split("(")[1]
    drag_n, speed = float(detail.split(" N at ")[0]), float(detail.split(" at ")[1].split()[0])
    assert 0.7 < drag_n / (1.0 * speed) < 1.3, s["drag"]
    assert max(s["rmse_m"].values()) < 0.15, s["rmse_m"]
