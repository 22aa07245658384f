"""Tune the PID comparator's position/velocity gains on the aggressive circle.

The PID row of Table I must be tuned as carefully as PX4's own: PX4's defaults
(MPC_XY_P 0.95, MPC_XY_VEL_P_ACC 1.8, I 0.4, D 0.2) are for gentle flight. This grid
search keeps PX4's structure and attitude gains and chooses the position P and velocity
P/I/D that minimise the mean horizontal RMSE on the aggressive circle, subject to the
step response settling without more than 20 % overshoot (so the winner is a usable
tuning, not one that only suits the circle). Vertical gains scale with the horizontal.

    python tools/tune_pid.py [--seeds 0,1] [--json out/tune_pid.json]

Prints every candidate and the best; copy the best into ``[pid]`` of
``offboard/defaults/controller.toml``.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from offboard.config.controller import load_controller_config
from offboard.config.profile import load_profile
from sitl_plant.lockstep import LoopRates, run_closed_loop
from sitl_plant.physics import load_vehicle

PROFILES = Path(__file__).resolve().parent.parent / "mission_profiles"


def fly(profile, overrides, seed):
    cfg = load_controller_config({"pid": overrides}, "<tune_pid>")
    r = profile.rates
    return run_closed_loop("pid", cfg, load_vehicle(profile.vehicle), profile.trajectory,
                           profile.wind, profile.sensors, seed,
                           LoopRates(r.plant_hz, r.inner_hz, r.outer_hz),
                           profile.score.initial_offset_m)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--json")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    circle = load_profile(PROFILES / "aggressive_circle.toml")
    step = load_profile(PROFILES / "step.toml")
    rows = []
    # PX4's defaults are the grid's low corner; D on the measured acceleration opposes
    # the feed-forward (PX4 applies it to vel_dot too), so it is searched from 0.
    grid = itertools.product([1.0, 1.5, 2.0, 3.0, 4.0], [3.0, 4.0, 6.0, 8.0, 10.0, 12.0, 16.0],
                             [0.5, 1.5, 3.0], [0.0, 0.2])
    for pos_p, vel_p, vel_i, vel_d in grid:
        over = {"pos_p_per_s": [pos_p, pos_p, pos_p],
                "vel_p_per_s": [vel_p, vel_p, 1.5 * vel_p],
                "vel_i_per_s2": [vel_i, vel_i, 2.0 * vel_i],
                "vel_d": [vel_d, vel_d, 0.0]}
        try:
            st = fly(step, over, 0)
        except FloatingPointError:
            continue
        overshoot = float((st.position_m[:, 0] - st.ref_position_m[-1, 0]).max())
        settled = float(np.abs(st.position_m[-250:, :2] - st.ref_position_m[-250:, :2]).max())
        if overshoot > 0.2 or settled > 0.05:
            print(f"{pos_p} {vel_p} {vel_i} {vel_d}: rejected on step "
                  f"(overshoot {overshoot:.2f} m, final error {settled:.3f} m)", flush=True)
            continue
        rmse = []
        for seed in seeds:
            tr = fly(circle, over, seed)
            e = tr.position_m[:, :2] - tr.ref_position_m[:, :2]
            rmse.append(float(np.sqrt(np.mean(e**2))))
        row = {"gains": over, "rmse_xy_m": float(np.mean(rmse)), "step_overshoot_m": overshoot}
        rows.append(row)
        print(f"{pos_p} {vel_p} {vel_i} {vel_d}: RMSE xy {row['rmse_xy_m']:.4f} m, "
              f"step overshoot {overshoot:.3f} m", flush=True)
    rows.sort(key=lambda r: r["rmse_xy_m"])
    print("best:", json.dumps(rows[0], indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
