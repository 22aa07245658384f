"""``offboard evaluate``: Table I and Figs. 4-7 in the in-process lockstep closed loop.

Every controller flies the same profile with the same seeds; a seed fixes the wind
(gust process and events) and the sensor noise and outliers, so each controller meets
identical disturbances. The observers see only measurements; the plant's truth is used
only here, to score. Figures are means over the seeds.

Estimation figures skip the first ``ESTIMATE_WARMUP_S`` of a run: both observers start
from a zero estimate, and the convergence from that arbitrary start is not what Figs. 4-5
compare. Tracking figures cover the whole run (``md_m``, ``rmse_m``, as Table I) and, as
``ss_md_m`` / ``ss_rmse_m``, the steady state from ``[score] steady_from_s`` on.

This module is CLI wiring: it is the one place outside the demo that imports
``sitl_plant`` (DESIGN.md, "Dependencies point one way").
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from offboard import metrics
from offboard.config.controller import profile_controller_config
from offboard.config.profile import Profile, load_profile
from offboard.control.cascade import CONTROLLERS
from sitl_plant.lockstep import ClosedLoopTrace, LoopRates, run_closed_loop
from sitl_plant.physics import load_vehicle

ESTIMATE_WARMUP_S = 1.0
LABELS = {"pid": "PID", "tc_eso": "TC + ESO", "proposed": "Proposed"}


@dataclass
class RunResult:
    controller: str
    seed: int
    trace: ClosedLoopTrace
    figures: dict[str, Any]
    wall_s: float


def profile_vehicle(profile: Profile):
    """The simulated vehicle of ``profile``: its preset with ``[vehicle] max_thrust_scale``."""
    from sitl_plant.physics.vehicle import with_max_thrust_scale

    return with_max_thrust_scale(load_vehicle(profile.vehicle), profile.vehicle_max_thrust_scale)


def reference_peaks(profile: Profile, rate_hz: float) -> dict[str, float]:
    """Peak speed and acceleration of the reference, sampled at the setpoint rate."""
    traj = profile.trajectory
    ts = np.arange(0.0, traj.duration_s, 1.0 / rate_hz)
    v = np.array([traj.sample(t).velocity_m_s for t in ts])
    a = np.array([traj.sample(t).acceleration_m_s2 for t in ts])
    return {
        "max_speed_m_s": float(np.max(np.linalg.norm(v, axis=1))),
        "max_accel_m_s2": float(np.max(np.linalg.norm(a, axis=1))),
        "duration_s": float(traj.duration_s),
    }


def score_trace(trace: ClosedLoopTrace, profile: Profile) -> dict[str, Any]:
    """The per-run figures of the JSON schema (see README)."""
    sc = profile.score
    ts = metrics.tracking_score(trace.t_s, trace.ref_position_m, trace.position_m,
                                sc.response_tolerance_m, sc.response_hold_s, sc.response_from_s)
    steady = trace.t_s >= sc.steady_from_s
    if np.count_nonzero(steady) < 2:
        raise ValueError(f"{profile.path}: score.steady_from_s = {sc.steady_from_s} s leaves "
                         f"no steady state in a {trace.t_s[-1]:.1f} s run")
    ss = metrics.tracking_score(trace.t_s[steady], trace.ref_position_m[steady],
                                trace.position_m[steady], sc.response_tolerance_m,
                                sc.response_hold_s)
    out: dict[str, Any] = {
        "md_m": dict(zip("xyz", sc_round(ts.md_m), strict=True)),
        "rmse_m": dict(zip("xyz", sc_round(ts.rmse_m), strict=True)),
        "ss_md_m": dict(zip("xyz", sc_round(ss.md_m), strict=True)),
        "ss_rmse_m": dict(zip("xyz", sc_round(ss.rmse_m), strict=True)),
        "response_time_s": {"x": ts.response_time_s[0], "y": ts.response_time_s[1]},
        "d_f_error_rms_n": None, "d_f_roughness_n_s": None,
        "d_l_error_rms_rad_s2": None, "d_l_roughness_rad_s3": None,
        "motor_saturation_fraction": trace.motor_saturation_fraction,
    }
    if trace.d_f_hat_n is not None:
        keep = trace.t_s >= ESTIMATE_WARMUP_S
        out["d_f_error_rms_n"] = metrics.estimate_error_rms(trace.d_f_hat_n[keep],
                                                            trace.d_f_true_n[keep])
        out["d_f_roughness_n_s"] = metrics.roughness(trace.t_s[keep], trace.d_f_hat_n[keep])
    if trace.d_l_hat_rad_s2 is not None:
        keep = trace.t_inner_s >= ESTIMATE_WARMUP_S
        out["d_l_error_rms_rad_s2"] = metrics.estimate_error_rms(
            trace.d_l_hat_rad_s2[keep], trace.d_l_true_rad_s2[keep])
        out["d_l_roughness_rad_s3"] = metrics.roughness(trace.t_inner_s[keep],
                                                        trace.d_l_hat_rad_s2[keep])
    return out


def sc_round(v: Sequence[float]) -> list[float]:
    return [float(x) for x in v]


def mean_figures(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds of every figure (nested dicts averaged key by key)."""
    first = runs[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        if isinstance(value, dict):
            out[key] = {k: float(np.mean([r[key][k] for r in runs])) for k in value}
        elif value is None:
            out[key] = None
        else:
            out[key] = float(np.mean([r[key] for r in runs]))
    return out


def evaluate(
    profile_path: str | Path,
    seeds: Sequence[int],
    controllers: Sequence[str],
    log: TextIO | None = sys.stderr,
    on_run: Callable[[RunResult], None] | None = None,
    gains: str | Path | None = None,
) -> tuple[dict[str, Any], list[RunResult]]:
    """Run every controller on every seed; return the JSON summary and the runs.
    ``gains``: a controller TOML over the defaults (``offboard tune``'s output)."""
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r} (allowed: {', '.join(CONTROLLERS)})")
    profile = load_profile(profile_path)
    cfg = profile_controller_config(profile, gains)
    vehicle = profile_vehicle(profile)
    rates = LoopRates(profile.rates.plant_hz, profile.rates.inner_hz, profile.rates.outer_hz)
    results: list[RunResult] = []
    total = len(seeds) * len(controllers)
    live = log is not None and log.isatty()
    for i, (seed, name) in enumerate((s, c) for s in seeds for c in controllers):
        def progress(t: float, i: int = i, name: str = name, seed: int = seed) -> None:
            if log is not None and live:
                print(f"\r[{i + 1}/{total}] {name:8s} seed {seed}: "
                      f"{t:5.1f}/{profile.duration_s:.1f} s", end="", file=log, flush=True)
        t0 = time.perf_counter()
        trace = run_closed_loop(
            name, cfg, vehicle, profile.trajectory, profile.wind, profile.sensors, seed,
            rates, profile.score.initial_offset_m, progress=progress,
        )
        result = RunResult(name, seed, trace, score_trace(trace, profile),
                           time.perf_counter() - t0)
        results.append(result)
        if log is not None:
            f = result.figures
            print(f"\r[{i + 1}/{total}] {name:8s} seed {seed}: RMSE x {f['rmse_m']['x']:.4f} "
                  f"y {f['rmse_m']['y']:.4f} m ({result.wall_s:.1f} s wall)", file=log, flush=True)
        if on_run is not None:
            on_run(result)
    summary = {
        "profile": profile.name,
        "seeds": list(seeds),
        "reference": reference_peaks(profile, profile.rates.outer_hz),
        "steady_from_s": profile.score.steady_from_s,
        "controllers": {
            c: mean_figures([r.figures for r in results if r.controller == c])
            for c in controllers
        },
    }
    return summary, results


def format_table(summary: dict[str, Any]) -> str:
    """Table I's layout, then the estimation figures of Figs. 4-5."""
    rows = [
        f"Profile {summary['profile']}, seeds {summary['seeds']} (means); reference peaks "
        f"{summary['reference']['max_speed_m_s']:.1f} m/s, "
        f"{summary['reference']['max_accel_m_s2']:.1f} m/s^2",
        "",
        f"{'':10s}{'MD [m]':^16s}{'RMSE [m]':^16s}{'Response time [s]':^18s}",
        f"{'':10s}{'x':>8s}{'y':>8s}{'x':>8s}{'y':>8s}{'x':>9s}{'y':>9s}",
    ]
    for name, f in summary["controllers"].items():
        rows.append(
            f"{LABELS.get(name, name):10s}{f['md_m']['x']:8.3f}{f['md_m']['y']:8.3f}"
            f"{f['rmse_m']['x']:8.4f}{f['rmse_m']['y']:8.4f}"
            f"{f['response_time_s']['x']:9.3f}{f['response_time_s']['y']:9.3f}"
        )
    rows += ["", f"steady state (t >= {summary.get('steady_from_s', 0.0):g} s)",
             f"{'':10s}{'MD [m]':^16s}{'RMSE [m]':^16s}",
             f"{'':10s}{'x':>8s}{'y':>8s}{'x':>8s}{'y':>8s}"]
    for name, f in summary["controllers"].items():
        rows.append(f"{LABELS.get(name, name):10s}{f['ss_md_m']['x']:8.3f}"
                    f"{f['ss_md_m']['y']:8.3f}{f['ss_rmse_m']['x']:8.4f}"
                    f"{f['ss_rmse_m']['y']:8.4f}")
    rows += ["", f"{'':10s}{'d_f err':>9s}{'d_f rough':>11s}{'d_l err':>10s}{'d_l rough':>11s}"
             f"{'motor sat':>11s}",
             f"{'':10s}{'[N]':>9s}{'[N/s]':>11s}{'[rad/s2]':>10s}{'[rad/s3]':>11s}{'[-]':>11s}"]

    def num(v: float | None, w: int, p: int) -> str:
        return f"{'-':>{w}s}" if v is None else f"{v:{w}.{p}f}"

    for name, f in summary["controllers"].items():
        rows.append(
            f"{LABELS.get(name, name):10s}{num(f['d_f_error_rms_n'], 9, 3)}"
            f"{num(f['d_f_roughness_n_s'], 11, 2)}{num(f['d_l_error_rms_rad_s2'], 10, 2)}"
            f"{num(f['d_l_roughness_rad_s3'], 11, 1)}{f['motor_saturation_fraction']:11.4f}"
        )
    return "\n".join(rows)


def write_json(summary: dict[str, Any], path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(path)
