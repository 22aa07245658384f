"""The envelope guard (offboard.companion.envelope) tick by tick, and in a flight on the
bundled plant: what ends our legs, never reported as done."""

from __future__ import annotations

import pytest

from offboard.companion.app import fly
from offboard.companion.envelope import EnvelopeGuard
from offboard.config.profile import Envelope
from offboard.types import VehicleState
from tests.plant_process import PROFILE, Plant, _run

DT_S = 0.004  # a 250 Hz tick


def _state(position_m, velocity_m_s=(0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(0.0, position_m, velocity_m_s, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                        (0.0, 0.0, 0.0))


def _run_guard(guard, n, position_m, thrust, ref=(0.0, 0.0, -5.0), ref_v=(0.0, 0.0, 0.0),
               v=(0.0, 0.0, 0.0), t0=0.0):
    """Ticks ``n`` samples; the first reason and the time it came, or (None, None)."""
    for k in range(n):
        t = t0 + k * DT_S
        why = guard.update(t, ref, ref_v, _state(position_m, v), thrust)
        if why is not None:
            return why, t
    return None, None


def test_a_tracking_error_beyond_the_bound_stops_at_once():
    guard = EnvelopeGuard(Envelope(max_tracking_error_m=3.0))
    # 2.9 m off: flies on; 3.1 m off: stops at the first tick
    assert _run_guard(guard, 100, (2.9, 0.0, -5.0), 0.5) == (None, None)
    why, t = _run_guard(guard, 100, (3.1, 0.0, -5.0), 0.5)
    assert t == 0.0 and why.startswith("tracking error 3.10 m beyond 3 m")


def test_thrust_saturated_for_the_set_time_without_a_break_stops():
    guard = EnvelopeGuard(Envelope(saturation_s=1.0))
    # 0.9 s at full thrust, one tick below, 0.9 s again: no stop (not without a break)
    assert _run_guard(guard, 226, (0.0, 0.0, -5.0), 1.0) == (None, None)
    assert _run_guard(guard, 1, (0.0, 0.0, -5.0), 0.98, t0=0.904) == (None, None)
    assert _run_guard(guard, 226, (0.0, 0.0, -5.0), 1.0, t0=0.908) == (None, None)
    # then, after a break, 1.0 s at full thrust: the stop comes at 1.0 s (250 ticks after
    # the first)
    assert _run_guard(guard, 1, (0.0, 0.0, -5.0), 0.98, t0=9.996) == (None, None)
    why, t = _run_guard(guard, 300, (0.0, 0.0, -5.0), 1.0, t0=10.0)
    assert t == pytest.approx(10.0 + 250 * DT_S) and why.startswith("thrust at its maximum")


def test_ground_contact_is_below_the_reference_and_still_for_0_3_s():
    guard = EnvelopeGuard(Envelope(ground_contact_m=0.5))
    on_ground = (0.0, 0.0, -4.4)  # 0.6 m below the reference at 5 m up
    # still below it for 0.3 s: ground contact (75 ticks after the first)
    why, t = _run_guard(guard, 100, on_ground, 0.7)
    assert t == pytest.approx(75 * DT_S) and why.startswith("ground contact: 0.60 m below")
    guard.reset()
    # not when the reference descends there (the vehicle follows it down, late), nor
    # when the vehicle moves vertically (a climb it is still making), nor 0.4 m below
    assert _run_guard(guard, 100, on_ground, 0.7, ref_v=(0.0, 0.0, 1.0)) == (None, None)
    assert _run_guard(guard, 100, on_ground, 0.7, v=(0.0, 0.0, -0.5)) == (None, None)
    assert _run_guard(guard, 100, (0.0, 0.0, -4.6), 0.7) == (None, None)


def test_the_guard_off_never_stops():
    guard = EnvelopeGuard(Envelope(enabled=False))
    assert _run_guard(guard, 500, (9.0, 0.0, -1.0), 1.0) == (None, None)


def test_a_flight_beyond_its_envelope_ends_aborted_with_a_brake_and_the_hold(tmp_path):
    # GIVEN the short hover flight on the plant whose position estimate jumps 0.5 m north
    #       for 0.1 s every second (the plant's sensor_spike faults, from its start to 60 s:
    #       some in every leg), the profile's tracking-error bound 0.2 m
    spikes = "".join(
        f'[[faults]]\nkind = "sensor_spike"\nstart_s = {t:.1f}\nduration_s = 0.1\n'
        f'sensor = "position"\nsize = [0.5, 0.0, 0.0]\n' for t in range(1, 60))
    (tmp_path / "spiked.toml").write_text(PROFILE + spikes)
    plant = Plant("px4", tmp_path, extra=("--profile", str(tmp_path / "spiked.toml")))
    plant.profile.write_text(PROFILE + "[envelope]\nmax_tracking_error_m = 0.2\n")
    try:
        # WHEN it flies
        s = _run(fly(plant.args(), log=plant.log))
    finally:
        plant.stop()
    # THEN the guard ends it in the take-off: a brake from where the vehicle is, the
    #      autopilot's hold and land, the result ABORTED with the reason, never DONE
    phases = [p for _, p, _ in s["transitions"]]
    assert s["result"] == "aborted", s["transitions"]
    assert phases[-3:] == ["takeoff", "hover", "aborted"], s["transitions"]
    assert s["transitions"][-2][2].startswith("envelope: tracking error")
    assert s["transitions"][-1][2].endswith("the autopilot's hold, then LAND")
    assert plant.saw("autopilot hold commanded") and plant.saw("autopilot land commanded")
    assert "track" not in phases and "done" not in phases


def test_envelope_table_rejects_a_bound_out_of_range(tmp_path):
    from offboard.config.profile import load_profile
    from offboard.config.schema import ConfigError

    path = tmp_path / "p.toml"
    path.write_text(PROFILE + "[envelope]\nmax_tracking_error_m = 0.01\n")
    with pytest.raises(ConfigError, match=r"envelope.max_tracking_error_m"):
        load_profile(path)
