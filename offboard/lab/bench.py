"""``offboard bench``: per-tick costs of the control path and the simulator (JSON out).

Speed is measured here, never asserted in tests. Figures are medians and 99th
percentiles of ``repeat`` timed calls (``time.perf_counter_ns``), after a warm-up, on
realistic inputs (states sampled from a closed-loop run of the aggressive circle):

- ``controller_step_us``: one full translational-loop update of ``proposed``: ANESO (24),
  law (25)-(26), attitude (27)-(29), flatness feed-forward, tilt-prioritized law (32)-(35),
  thrust model. Target <= 25 us median on the project's 2-core machine.
- ``inner_step_us``: one rotational-loop update (31), (36) plus allocation (7).
- ``plant_step_us``: one 1 kHz RK4 plant step with wind and sensor recording.
- ``sim_real_time_factor``: simulated seconds per wall second of the evaluate loop
  (``proposed`` on the aggressive circle). Target >= 10.

With ``--mavlink`` (``run_mavlink_bench``): one real flight per backend (``pymavlink``,
``mavsdk``) of ``offboard demo`` on the hover profile, in the same run, reporting the
achieved setpoint rate against the requested 250 Hz and the end-to-end latency
(telemetry datagram received -> setpoint sent) p50/p99. Targets: p50 <= 300 us,
p99 <= 2 ms, rate >= 99 % of requested.
"""

from __future__ import annotations

import gc
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from offboard.config.controller import load_controller_config
from offboard.config.profile import load_profile
from sitl_plant.lockstep import (
    LoopRates,
    measured_state,
    rotor_geometry,
    run_closed_loop,
    vehicle_thrust_model,
)
from sitl_plant.physics import QuadrotorPlant, Sensors, WindField, load_vehicle

PROFILE = Path(__file__).resolve().parents[2] / "mission_profiles" / "aggressive_circle.toml"


def _stats(samples_ns: list[int]) -> dict[str, float]:
    us = np.asarray(samples_ns) / 1000.0
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
            "n": int(us.size)}


def _time_calls(fn, args_list: list[tuple], repeat: int) -> dict[str, float]:
    for args in args_list[:50]:
        fn(*args)
    out = []
    clock = time.perf_counter_ns
    n = len(args_list)
    gc.disable()
    try:
        for i in range(repeat):
            args = args_list[i % n]
            t0 = clock()
            fn(*args)
            out.append(clock() - t0)
    finally:
        gc.enable()
    return _stats(out)


def run_bench(repeat: int = 2000, sim_seconds: float = 5.0,
              profile_path: str | Path = PROFILE) -> dict[str, Any]:
    from offboard.control.allocation import Allocator
    from offboard.control.cascade import make_position_controller, make_rate_loop

    profile = load_profile(profile_path)
    cfg = load_controller_config(profile.controller, str(profile.path))
    vehicle = load_vehicle(profile.vehicle)
    tm = vehicle_thrust_model(vehicle)
    traj = profile.trajectory

    # Realistic inputs: measurements along the flown circle.
    plant = QuadrotorPlant(vehicle, WindField(profile.wind, 0), position_m=traj.start_position_m)
    sensors = Sensors(profile.sensors, 0, plant.dt_s)
    sensors.record(plant)
    ctrl = make_position_controller("proposed", cfg, vehicle.mass_kg, tm)
    dt_out = 1.0 / profile.rates.outer_hz
    inputs = []
    for k in range(min(repeat, 2000)):
        t = 6.0 + k * dt_out  # cruise
        ref = traj.sample(t)
        inputs.append((measured_state(sensors.measure()), ref, dt_out))
    controller_step = _time_calls(ctrl.update, inputs, repeat)

    rate_loop = make_rate_loop("proposed", cfg, vehicle.inertia_kg_m2,
                               vehicle.motor_time_constant_s)
    alloc = Allocator(rotor_geometry(vehicle))
    rng = np.random.default_rng(0)

    def inner(gyro, cmd, dt, f):
        tau = rate_loop.update(gyro, cmd, dt)
        a = alloc.allocate(f, tau)
        rate_loop.applied(a.torque_n_m, a.saturated)

    inner_inputs = [
        (tuple(rng.normal(0, 0.5, 3).tolist()), tuple(rng.normal(0, 0.5, 3).tolist()), 0.001,
         float(rng.uniform(10, 25)))
        for _ in range(500)
    ]
    inner_step = _time_calls(inner, inner_inputs, repeat)

    wind = WindField(profile.wind, 0)
    p2 = QuadrotorPlant(vehicle, wind, position_m=(0.0, 0.0, -20.0))
    s2 = Sensors(profile.sensors, 0, p2.dt_s)
    r = vehicle.hover_rotor_speed_rad_s

    def plant_step(cmd):
        wind.step(0.001)
        p2.step(cmd)
        s2.record(p2)

    plant_inputs = [(tuple((r * (1 + 0.05 * x)) for x in rng.normal(0, 1, 4).tolist()),)
                    for _ in range(500)]
    plant_step_stats = _time_calls(plant_step, plant_inputs, repeat)

    # The flight trace on the per-tick path: write() only keeps the row; its formatting
    # and file write happen in the drain task (trace_drain_row_us, per row, off the path).
    import tempfile

    from offboard.companion.flight import TRACE_COLUMNS
    from offboard.companion.trace import TraceWriter

    row = (12.345678, 2345.678, "track", *([1.23456789] * (len(TRACE_COLUMNS) - 3)))
    with tempfile.TemporaryDirectory() as tmp:
        trace = TraceWriter(Path(tmp) / "bench.csv", TRACE_COLUMNS)
        trace_write = _time_calls(trace.write, [(row,)], repeat)
        t0 = time.perf_counter_ns()
        drained = trace.drain()
        trace_drain_row_us = (time.perf_counter_ns() - t0) / 1000.0 / max(1, drained)
        trace.close()

    # Real-time factor of the evaluate loop on a truncated circle.
    rates = LoopRates(profile.rates.plant_hz, profile.rates.inner_hz, profile.rates.outer_hz)

    sim_s = min(sim_seconds, traj.duration_s)
    t0 = time.perf_counter()
    run_closed_loop("proposed", cfg, vehicle, traj, profile.wind, profile.sensors, 0, rates,
                    profile.score.initial_offset_m, duration_s=sim_s)
    wall = time.perf_counter() - t0
    return {
        "machine": {"python": platform.python_version(), "processor": platform.machine(),
                    "system": platform.system()},
        "controller_step_us": controller_step,
        "inner_step_us": inner_step,
        "plant_step_us": plant_step_stats,
        "trace_write_us": trace_write,
        "trace_drain_row_us": trace_drain_row_us,
        "sim_real_time_factor": sim_s / wall,
        "targets": {"controller_step_us_median": 25.0, "sim_real_time_factor": 10.0},
    }


def format_bench(r: dict[str, Any]) -> str:
    rows = []
    for key in ("controller_step_us", "inner_step_us", "plant_step_us", "trace_write_us"):
        s = r[key]
        rows.append(f"{key:22s} median {s['median']:7.2f} us   p99 {s['p99']:7.2f} us")
    rows.append(f"{'trace_drain_row_us':22s} {r['trace_drain_row_us']:7.2f} us per row, "
                "in the drain task")
    rows.append(f"{'sim_real_time_factor':22s} {r['sim_real_time_factor']:.1f} x")
    return "\n".join(rows)


def run_mavlink_bench(profile: str | Path = PROFILE.parent / "hover.toml",
                      log_dir: str = "logs/bench") -> dict[str, Any]:
    """Fly ``profile`` once per backend through the bundled plant; side-by-side figures."""
    import asyncio

    from offboard.companion.app import demo

    out: dict[str, Any] = {"profile": str(profile), "backends": {}}
    for backend in ("pymavlink", "mavsdk"):
        s = asyncio.run(demo(str(profile), backend=backend, log_dir=log_dir,
                             log=lambda _line: None))
        out["backends"][backend] = {
            "result": s.get("result"),
            "setpoint_rate_hz": s.get("setpoint_rate_hz"),
            "requested_rate_hz": s.get("requested_rate_hz"),
            "setpoint_rate_fraction": (s.get("setpoint_rate_hz", 0.0)
                                       / s.get("requested_rate_hz", 250.0)),
            "e2e_latency_us": s.get("e2e_latency_us", {"p50": None, "p99": None}),
            "rmse_m": s.get("rmse_m"),
        }
    out["targets"] = {"e2e_latency_us_p50": 300.0, "e2e_latency_us_p99": 2000.0,
                      "setpoint_rate_fraction": 0.99}
    return out


def format_mavlink_bench(r: dict[str, Any]) -> str:
    rows = [f"{'backend':10s}{'result':>8s}{'rate Hz':>9s}{'of req':>8s}{'p50 us':>8s}"
            f"{'p99 us':>8s}"]
    for name, b in r["backends"].items():
        rows.append(f"{name:10s}{b['result']:>8s}{b['setpoint_rate_hz'] or 0:9.1f}"
                    f"{100 * b['setpoint_rate_fraction']:7.1f}%"
                    f"{b['e2e_latency_us']['p50'] or 0:8.0f}{b['e2e_latency_us']['p99'] or 0:8.0f}")
    return "\n".join(rows)


def run_campaign_bench(runs_per_worker: int = 8, run_s: float = 6.0,
                       profile: str | Path = PROFILE) -> dict[str, Any]:
    """Campaign throughput on Dask: runs per second with 1 worker and with one per core.

    Each run is the first ``run_s`` of ``profile`` (proposed, its own seed); each cluster
    is warmed up (one run per worker) before ``runs_per_worker`` x workers runs are timed
    from the first submit to the last result. The per-run real-time factor (simulated /
    wall seconds, per core) is the median over the timed runs.
    """
    import os

    from dask.distributed import wait

    from offboard.lab.campaign import RunSpec, dask_client, run_one

    def specs(n: int, first_seed: int) -> list[RunSpec]:
        return [RunSpec("bench", str(Path(profile).resolve()), 0, (), "proposed",
                        first_seed + k, run_s) for k in range(n)]

    out: dict[str, Any] = {"campaign_run_s": run_s}
    rtf: list[float] = []
    cores = os.cpu_count() or 1
    for label, n_workers in (("1", 1), ("all", cores)):
        with dask_client(workers=n_workers) as client:
            wait(client.map(run_one, specs(n_workers, 10_000), pure=False))  # warm-up
            todo = specs(runs_per_worker * n_workers, 0)
            t0 = time.perf_counter()
            rows = client.gather(client.map(run_one, todo, pure=False))
            wall = time.perf_counter() - t0
        out[f"campaign_runs_per_s_{label}"] = len(todo) / wall
        rtf += [r["sim_s"] / r["wall_s"] for r in rows]
    out["campaign_workers_all"] = cores
    out["campaign_speedup"] = out["campaign_runs_per_s_all"] / out["campaign_runs_per_s_1"]
    out["campaign_sim_real_time_factor_per_core"] = float(np.median(rtf))
    out["campaign_targets"] = {"campaign_speedup_2_workers": 1.8,
                               "campaign_sim_real_time_factor_per_core": 20.0}
    return out


def format_campaign_bench(r: dict[str, Any]) -> str:
    return (f"campaign ({r['campaign_run_s']:g} s runs): {r['campaign_runs_per_s_1']:.2f} "
            f"runs/s on 1 worker, {r['campaign_runs_per_s_all']:.2f} on "
            f"{r['campaign_workers_all']} (x{r['campaign_speedup']:.2f}); per run "
            f"{r['campaign_sim_real_time_factor_per_core']:.1f} x real time per core")
