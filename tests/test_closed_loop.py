"""Closed-loop tests: each controller flies the bundled plant in lockstep (hover, step,
every trajectory type), and ``offboard evaluate`` writes its documented table and JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from offboard.cli import main as offboard_main
from offboard.config.controller import load_controller_config
from offboard.config.profile import load_profile
from offboard.control.cascade import CONTROLLERS
from offboard.lab.evaluate import evaluate, format_table
from sitl_plant.lockstep import LoopRates, run_closed_loop
from sitl_plant.physics import load_vehicle

PROFILES = Path(__file__).resolve().parent.parent / "mission_profiles"


def _fly(controller: str, profile_name: str, seed: int = 0):
    profile = load_profile(PROFILES / profile_name)
    cfg = load_controller_config(profile.controller, str(profile.path))
    r = profile.rates
    return profile, run_closed_loop(
        controller, cfg, load_vehicle(profile.vehicle), profile.trajectory, profile.wind,
        profile.sensors, seed, LoopRates(r.plant_hz, r.inner_hz, r.outer_hz),
        profile.score.initial_offset_m,
    )


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_hover_holds_position(controller):
    # GIVEN the hover profile (light wind, noisy sensors, no outliers)
    # WHEN each controller holds (0, 0, -10) for 10 s
    # THEN the true position stays within 0.15 m of the setpoint after 2 s, and the
    #      observer-based controllers estimate the (small) disturbance force.
    _, tr = _fly(controller, "hover.toml")
    err = np.linalg.norm(tr.position_m - tr.ref_position_m, axis=1)
    assert err[tr.t_s >= 2.0].max() < 0.15
    assert (tr.d_f_hat_n is None) == (controller == "pid")
    assert tr.motor_saturation_fraction < 0.01


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_step_response_settles(controller):
    # GIVEN a 1 m north + 1 m east step at t = 2 s in still air
    # WHEN each controller responds
    # THEN it settles within 0.1 m of the new position (response time well under the
    #      6 s left), overshoot below 30 %, altitude held within 0.25 m (a 1.4 m position
    #      step demands far more than the tilt limit gives; the altitude dips while the
    #      vehicle tilts).
    profile, tr = _fly(controller, "step.toml")
    err = tr.position_m - tr.ref_position_m
    after = tr.t_s >= profile.score.response_from_s + 4.0
    assert np.abs(err[after, :2]).max() < 0.1
    assert np.abs(err[:, 2]).max() < 0.25
    # Overshoot: position beyond the target along the step direction.
    assert (tr.position_m[:, 0] - tr.ref_position_m[-1, 0]).max() < 0.3


@pytest.fixture(scope="module")
def circle_summary():
    summary, _ = evaluate(PROFILES / "aggressive_circle.toml", [0], list(CONTROLLERS),
                          log=None)
    return summary


def test_aggressive_circle_reference_peaks(circle_summary):
    # THEN the reference is the paper's aggressive test: >= 14 m/s and >= 19 m/s^2.
    ref = circle_summary["reference"]
    assert ref["max_speed_m_s"] >= 14.0
    assert ref["max_accel_m_s2"] >= 19.0


# The controllers' orderings (tracking, estimate smoothness) are asserted on 20-seed
# confidence intervals in tests/test_campaign.py, not on a few picked seeds.


def test_table_has_table_one_layout(circle_summary):
    text = format_table(circle_summary)
    assert "MD [m]" in text and "RMSE [m]" in text and "Response time [s]" in text
    assert "steady state (t >= 3 s)" in text
    for label in ("PID", "TC + ESO", "Proposed"):
        assert label in text
    # the steady-state MD is the tracking's own worst error, not the 0.5 m start offset
    for f in circle_summary["controllers"].values():
        assert f["md_m"]["x"] >= 0.49 and f["ss_md_m"]["x"] < 0.4


POLYLINE = """
[profile]
name = "polyline_square"
[trajectory]
type = "polyline"
waypoints_m = [[0.0, 0.0, -10.0], [15.0, 0.0, -10.0], [15.0, 15.0, -12.0], [0.0, 15.0, -12.0]]
speed_m_s = 8.0
ramp_s = 2.0
[sensors]
outlier_probability = 0.005
"""


@pytest.mark.parametrize("profile_name", ["figure8.toml", "helix.toml", "waypoints_fast.toml",
                                          "polyline"])
def test_every_trajectory_type_is_tracked_in_closed_loop(profile_name, tmp_path):
    # GIVEN each trajectory type as a profile (figure-8 at 10 m/s, helix at 8 m/s, min-snap
    #       waypoints peaking at 13 m/s, a polyline square at 8 m/s with blended corners)
    if profile_name == "polyline":
        (tmp_path / "polyline.toml").write_text(POLYLINE)
        path = tmp_path / "polyline.toml"
    else:
        path = PROFILES / profile_name
    # WHEN Proposed flies it in the lockstep closed loop (seed 0)
    summary, _ = evaluate(path, [0], ["proposed"], log=None)
    f = summary["controllers"]["proposed"]
    # THEN it tracks within 0.15 m steady-state RMSE per axis without saturating motors
    assert max(f["ss_rmse_m"].values()) < 0.15, f["ss_rmse_m"]
    assert f["motor_saturation_fraction"] < 0.05


def test_evaluate_cli_writes_json_and_plots(tmp_path, capsys):
    # GIVEN the step profile, one seed, two controllers
    # WHEN `offboard evaluate` runs with --json and --plots
    # THEN the JSON follows the documented schema and the five figures exist.
    out = tmp_path / "ev.json"
    rc = offboard_main(["evaluate", "--profile", str(PROFILES / "step.toml"), "--seeds", "1",
                        "--controllers", "pid,proposed", "--json", str(out),
                        "--plots", str(tmp_path / "plots")])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["profile"] == "step" and doc["seeds"] == [0]
    assert set(doc["reference"]) == {"max_speed_m_s", "max_accel_m_s2", "duration_s"}
    prop = doc["controllers"]["proposed"]
    assert set(prop) == {"md_m", "rmse_m", "ss_md_m", "ss_rmse_m", "response_time_s",
                         "d_f_error_rms_n",
                         "d_f_roughness_n_s", "d_l_error_rms_rad_s2", "d_l_roughness_rad_s3",
                         "motor_saturation_fraction"}
    assert set(prop["md_m"]) == {"x", "y", "z"} and set(prop["response_time_s"]) == {"x", "y"}
    assert all(math.isfinite(v) for v in prop["rmse_m"].values())
    assert 0.2 < prop["response_time_s"]["x"] < 4.0
    assert doc["controllers"]["pid"]["d_f_error_rms_n"] is None
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["fig4_d_f.png", "fig5_d_l.png", "fig6a_trajectory.png",
                     "fig6b_tracking_error.png", "fig7_velocity_acceleration.png"]
    assert "Response time" in capsys.readouterr().out


def test_evaluate_cli_rejects_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((PROFILES / "step.toml").read_text().replace("duration_s = 8.0",
                                                               "duration_s = -8.0"))
    assert offboard_main(["evaluate", "--profile", str(bad), "--seeds", "1"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "trajectory.duration_s" in err
    with pytest.raises(SystemExit):
        offboard_main(["evaluate", "--controllers", "pid,lqr"])
    assert "lqr" in capsys.readouterr().err


def test_bench_cli_writes_its_documented_keys(tmp_path):
    # GIVEN `offboard bench` with tiny sample counts (keys only: speed is not asserted)
    out = tmp_path / "bench.json"
    rc = offboard_main(["bench", "--repeat", "20", "--sim-seconds", "0.2", "--json", str(out)])
    doc = json.loads(out.read_text())
    # THEN it ran on the shipped profile and wrote every documented key
    assert rc == 0
    for key in ("controller_step_us", "inner_step_us", "plant_step_us", "trace_write_us"):
        assert doc[key]["median"] > 0.0 and doc[key]["n"] == 20, key
    assert doc["trace_drain_row_us"] > 0.0 and doc["sim_real_time_factor"] > 0.0
