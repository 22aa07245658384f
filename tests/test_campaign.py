"""Campaigns on a real Dask cluster (2 local worker processes): the spec, the store that
survives a killed worker and resumes, the paired statistics, and the paper's claims
asserted on their confidence intervals over 20 seeds."""

from __future__ import annotations

import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from offboard.config.profile import load_profile
from offboard.config.schema import ConfigError
from offboard.lab.campaign import ResultStore, load_campaign, run_campaign
from offboard.lab.stats import compare, paired_ratio

PROFILES = Path(__file__).resolve().parent.parent / "mission_profiles"


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=":0")
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def _spec(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(body.replace("PROFILES", str(PROFILES)))
    return path


HOVER_STUDY = """
[campaign]
name = "hover_study"
profiles = ["PROFILES/hover.toml"]
controllers = ["tc_eso", "proposed"]
seeds = 6
duration_s = 4.0
[grid]
"sensors.position_noise_m" = [0.01, 0.03]
"""


def test_spec_errors_name_the_file_and_key(tmp_path):
    # (text of HOVER_STUDY replaced, by what) -> the key the message must name
    grid = '"sensors.position_noise_m" = [0.01, 0.03]'
    cases = {
        ('["tc_eso", "proposed"]', '["aneso"]'): "campaign.controllers",
        ("seeds = 6", "seeds = 0"): "campaign.seeds",
        ("seeds = 6", 'seeds = "many"'): "campaign.seeds",
        ("duration_s = 4.0", "duration_s = 2.0"): "campaign.duration_s",
        (grid, '"sensors.position_noize_m" = [0.1]'): "sensors.position_noize_m",
        (grid, '"sensors.position_noise_m" = [-1.0]'): "sensors.position_noise_m",
        (grid, '"sensors.position_noise_m" = 0.1'): "grid.sensors.position_noise_m",
        ("[grid]\n" + grid, "[sample]\nranges = {}"): "sample.ranges",
    }
    for (old, new), key in cases.items():
        assert old in HOVER_STUDY
        with pytest.raises(ConfigError) as err:
            load_campaign(_spec(tmp_path, HOVER_STUDY.replace(old, new)))
        assert key in str(err.value), (new, str(err.value))
        assert str(err.value).startswith(str(tmp_path / "study.toml")), str(err.value)


def test_grid_and_sobol_regimes_and_stable_run_ids(tmp_path):
    c = load_campaign(_spec(tmp_path, HOVER_STUDY))
    # 1 profile x 2 regimes x 6 seeds x 2 controllers, unique and stable ids
    runs = c.runs()
    assert len(runs) == 24 and len({r.run_id for r in runs}) == 24
    assert [r.run_id for r in load_campaign(_spec(tmp_path, HOVER_STUDY)).runs()] == \
        [r.run_id for r in runs]
    assert [dict(g) for g in c.regimes] == [{"sensors.position_noise_m": 0.01},
                                           {"sensors.position_noise_m": 0.03}]
    sobol = HOVER_STUDY.split("[grid]")[0] + """[sample]
method = "sobol"
n = 8
ranges = { "sensors.position_noise_m" = [0.0, 0.05], "wind.mean_m_s" = [1.0, 1.0] }
"""
    with pytest.raises(ConfigError, match="wind.mean_m_s"):  # a vector key, a scalar range
        load_campaign(_spec(tmp_path, sobol))
    sobol = sobol.replace(', "wind.mean_m_s" = [1.0, 1.0]', "")
    regimes = load_campaign(_spec(tmp_path, sobol)).regimes
    values = [dict(r)["sensors.position_noise_m"] for r in regimes]
    assert len(values) == 8 and all(0.0 <= v <= 0.05 for v in values)
    # a scrambled Sobol sample covers each half of the range with half the points
    assert sum(v < 0.025 for v in values) == 4


def test_overrides_reach_the_profile():
    p = load_profile(PROFILES / "hover.toml", {"sensors.position_noise_m": 0.07,
                                               "score.steady_from_s": 4.0})
    assert p.sensors.position_noise_m == 0.07 and p.score.steady_from_s == 4.0


def test_campaign_survives_a_killed_worker_stores_every_run_once_and_resumes(tmp_path,
                                                                            client):
    # GIVEN a 24-run campaign on the 2-worker cluster
    campaign = load_campaign(_spec(tmp_path, HOVER_STUDY))
    pids = list(client.run(os.getpid).values())
    killed = []

    def progress(done: int, todo: int, elapsed_s: float) -> None:
        if done == 3 and not killed:  # WHEN a worker process is killed mid-campaign
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    result = run_campaign(campaign, client=client, progress=progress)
    # THEN its run is retried elsewhere: every run stored exactly once, none failed
    assert killed and result.done == 24 and result.failed == 0, result
    store = ResultStore(campaign.store)
    rows = store.rows()
    store.close()
    assert len(rows) == 24 and len({r["run_id"] for r in rows}) == 24
    assert all(math.isfinite(r["ss_rmse_x_m"]) and r["sim_s"] >= 3.99 for r in rows)
    # WHEN it is started again THEN nothing is run twice
    again = run_campaign(campaign, client=client)
    assert (again.done, again.skipped) == (0, 24)


def test_paired_bootstrap_interval_covers_a_known_ratio():
    # GIVEN pairs whose true ratio of means is 0.9 (b ~ 1 + noise, a = 0.9 b + noise)
    rng = np.random.default_rng(1)
    b = 1.0 + 0.1 * rng.standard_normal(400)
    a = 0.9 * b + 0.02 * rng.standard_normal(400)
    ratio, low, high, wins = paired_ratio(a, b)
    # THEN the interval contains 0.9, excludes 1, and is about as wide as the normal
    # approximation of a ratio's standard error predicts: 2 x 1.96 x sd(a - 0.9 b)/mean(b)
    # / sqrt(n) (the ratio's delta-method width)
    assert low < 0.9 < high < 1.0
    expected = 2 * 1.96 * np.std(a - ratio * b) / np.mean(b) / math.sqrt(400)
    assert (high - low) == pytest.approx(expected, rel=0.15)
    assert wins > 0.99


CLAIMS_STUDY = """
[campaign]
name = "NAME"
profiles = ["PROFILES/{profile}.toml"]
controllers = {controllers}
seeds = 20
duration_s = 10.0
"""


@pytest.fixture(scope="module")
def claims(tmp_path_factory, client):
    """20 seeds of the paper's circle, the first 10 s (settle, the 5 s ramp to 14.3 m/s,
    4 s at 2 g): nominal sensing with every controller, noisy sensing with the two
    observer cascades."""
    by_profile: dict[str, list] = {}
    for profile, controllers in (("aggressive_circle", '["pid", "tc_eso", "proposed"]'),
                                 ("aggressive_circle_noisy", '["tc_eso", "proposed"]')):
        text = (CLAIMS_STUDY.replace("NAME", profile).replace("{profile}", profile)
                .replace("{controllers}", controllers))
        campaign = load_campaign(_spec(tmp_path_factory.mktemp(profile), text))
        result = run_campaign(campaign, client=client)
        assert result.failed == 0
        store = ResultStore(campaign.store)
        by_profile[profile] = store.rows()
        store.close()
    return by_profile


def test_observer_cascades_beat_the_pid_over_20_seeds(claims):
    # THEN on the nominal circle both observer-based cascades track better than the
    # PX4-style PID, significantly (95 % CI of the paired RMSE ratio below 1)
    rows = claims["aggressive_circle"]
    for a in ("proposed", "tc_eso"):
        r = compare(rows, a, "pid", "ss_rmse_xy_m")
        assert r.n == 20 and r.high < 1.0, r.describe()


def test_aneso_estimate_is_smoother_and_no_less_accurate_over_20_seeds(claims):
    # THEN ANESO's disturbance-force estimate is at most half as rough as the linear
    # ESO's with the same gains (CI upper bound), and its error is not significantly
    # larger (CI lower bound <= 1.1)
    rows = claims["aggressive_circle"]
    rough = compare(rows, "proposed", "tc_eso", "d_f_roughness_n_s")
    err = compare(rows, "proposed", "tc_eso", "d_f_error_rms_n")
    assert rough.high <= 0.5, rough.describe()
    assert err.low <= 1.1, err.describe()


def test_paper_tracking_claim_over_20_seeds(claims):
    # The paper's ordering Proposed < TC + ESO on tracking, tested on its CI (README
    # "Findings"). Nominal (RTK-class) sensing: not reproduced, Proposed is worse, by at
    # most 2 % (the interval lies in (1, 1.02]); degraded sensing (twice the velocity
    # noise, 4x outliers): reproduced, Proposed better (upper bound < 1).
    nominal = compare(claims["aggressive_circle"], "proposed", "tc_eso", "ss_rmse_xy_m")
    noisy = compare(claims["aggressive_circle_noisy"], "proposed", "tc_eso", "ss_rmse_xy_m")
    print(nominal.describe(), noisy.describe(), sep="\n")
    assert 1.0 < nominal.low and nominal.high <= 1.02, nominal.describe()
    assert noisy.high < 1.0, noisy.describe()
    # and Proposed holds the 2 g circle within 0.15 m (mean steady-state RMSE per axis)
    rows = [r for r in claims["aggressive_circle"] if r["controller"] == "proposed"]
    for axis in "xy":
        assert np.mean([r[f"ss_rmse_{axis}_m"] for r in rows]) <= 0.15


def test_bench_reports_campaign_throughput_keys():
    # GIVEN the campaign benchmark with 1 timed run per worker, 4 s runs
    from offboard.lab.bench import run_campaign_bench

    r = run_campaign_bench(runs_per_worker=1, run_s=4.0)
    # THEN it reports the documented keys (values are measured, not asserted: bench only)
    for key in ("campaign_runs_per_s_1", "campaign_runs_per_s_all", "campaign_speedup",
                "campaign_sim_real_time_factor_per_core"):
        assert r[key] > 0.0, (key, r)
    assert r["campaign_workers_all"] == os.cpu_count()


TUNE = """
[tune]
name = "t"
controllers = ["pid", "proposed"]
profiles = ["PROFILES/aggressive_circle.toml"]
seeds = [0]
duration_s = 4.0
trials = TRIALS
step_profile = "PROFILES/step.toml"
max_step_overshoot_m = 0.5
max_step_response_s = 6.0
max_motor_saturation = 0.2
[params.pid]
"pid.pos_p_per_s" = { low = 1.0, high = 3.0, scale = [1.0, 1.0, 1.0] }
"pid.vel_p_per_s" = { low = 6.0, high = 12.0, scale = [1.0, 1.0, 1.5] }
[params.proposed]
"observer.translational.theta_d_per_s" = { low = 0.3, high = 1.5, log = true }
"""


def test_tune_gives_every_controller_the_same_budget_resumes_and_writes_gains(tmp_path,
                                                                             client):
    import optuna

    from offboard.config.controller import load_gains, profile_controller_config
    from offboard.lab.tune import load_tune, run_tune

    # GIVEN a tuning of pid and proposed, 4 trials each, on the 2-worker cluster
    spec = load_tune(_spec(tmp_path, TUNE.replace("TRIALS", "4")))
    # WHEN it runs, THEN both studies hold the budget of trials (parallel workers stop at
    # it; two finishing at the same instant may both start one more), each writes its best
    # feasible gains as a controller TOML
    results = run_tune(spec, client=client)
    counts = {r.controller: r.trials for r in results}
    assert all(4 <= n <= 5 for n in counts.values()) and set(counts) == {"pid", "proposed"}
    pid = next(r for r in results if r.controller == "pid")
    tables = load_gains(pid.output)
    best = pid.best_params["pid.pos_p_per_s"]
    assert tables["pid"]["pos_p_per_s"] == pytest.approx([best] * 3, rel=1e-5)
    # and `--gains` makes a flight use them, and `offboard evaluate --gains` flies them
    cfg = profile_controller_config(load_profile(PROFILES / "step.toml"), pid.output)
    assert cfg.pid.pos_p_per_s[0] == pytest.approx(best, rel=1e-5)
    from offboard.cli import main as offboard_main

    out = tmp_path / "ev.json"
    assert offboard_main(["evaluate", "--profile", str(PROFILES / "step.toml"), "--seeds", "1",
                          "--controllers", "pid", "--gains", str(pid.output),
                          "--json", str(out)]) == 0
    assert out.exists()
    # WHEN started again with a budget of 6, THEN it resumes from the stored study
    more = run_tune(load_tune(_spec(tmp_path, TUNE.replace("TRIALS", "6"))), client=client)
    assert all(6 <= r.trials <= 7 for r in more), more
    study = optuna.load_study(study_name="t-pid", storage=spec.storage)
    assert len(study.trials) == next(r.trials for r in more if r.controller == "pid")


def test_thrust_margin_is_a_profile_key_that_reaches_the_simulated_vehicle():
    # GIVEN the x390 preset (thrust-to-weight 3.5) and the aggressive circle, which needs
    #       about 2.3 g of thrust at cruise
    from offboard.lab.campaign import RunSpec, run_one
    from offboard.lab.evaluate import profile_vehicle
    from sitl_plant.physics import load_vehicle

    base = load_vehicle("x390")
    p = load_profile(PROFILES / "aggressive_circle.toml", {"vehicle.max_thrust_scale": 0.6})
    v = profile_vehicle(p)
    # THEN max_thrust_scale scales the maximum thrust and leaves the hover alone
    assert v.max_thrust_n == pytest.approx(0.6 * base.max_thrust_n, rel=1e-9)
    assert v.hover_rotor_speed_rad_s == pytest.approx(base.hover_rotor_speed_rad_s)
    with pytest.raises(ConfigError, match="vehicle.max_thrust_scale"):
        load_profile(PROFILES / "aggressive_circle.toml", {"vehicle.max_thrust_scale": 0.1})
    # AND with a 2.1 thrust-to-weight the 2 g cruise saturates the motors far more often
    rows = [run_one(RunSpec("t", str(PROFILES / "aggressive_circle.toml"), 0,
                            (("vehicle.max_thrust_scale", s),), "proposed", 0, 10.0))
            for s in (1.0, 0.6)]
    assert rows[1]["motor_saturation_fraction"] > rows[0]["motor_saturation_fraction"] + 0.05
