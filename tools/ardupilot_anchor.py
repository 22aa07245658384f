"""ArduPilot's own GUIDED position controller on a profile's trajectory: the anchor that
``offboard fly`` is compared against on real ArduCopter SITL.

It flies what a user of ArduPilot alone would: SET_POSITION_TARGET_LOCAL_NED with
position, velocity and acceleration targets (type_mask 0xC00: yaw and yaw rate ignored,
heading held) streamed at 50 Hz along the same reference, with ArduPilot's limits on
GUIDED position targets raised to their documented maxima (WPNAV_SPEED 2000 cm/s,
WPNAV_ACCEL 500 cm/s^2, ANGLE_MAX 8000 cdeg; the values before are restored at the end),
and scores the TRACK part exactly as ``offboard fly`` does (``offboard.metrics``, on the
autopilot's LOCAL_POSITION_NED). Take-off is ArduPilot's MAV_CMD_NAV_TAKEOFF, the
transfer to the start a position target, the landing its LAND.

    python tools/ardupilot_anchor.py --connect tcp://127.0.0.1:5760 \\
        --profile mission_profiles/ardupilot_sitl/circle_05g.toml [--json out/anchor.json]

Runs against any ArduCopter (SITL or real) with GUIDED; it waits for the EKF as the
companion does. Uses the project's MAVLink stack (``offboard.mavlink``,
``offboard.companion.vehicle``), not mavutil.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from offboard import metrics
from offboard.companion.readiness import estimator_waits
from offboard.companion.vehicle import MAV_COMP_ID_ONBOARD_COMPUTER, VehicleSession
from offboard.config.profile import load_profile
from offboard.mavlink import open_link
from offboard.mavlink.dialect import Flavor, Mode

STREAM_HZ = 50.0
RAISED = {"WPNAV_SPEED": 2000.0, "WPNAV_ACCEL": 500.0, "ANGLE_MAX": 8000.0}
MAV_FRAME_LOCAL_NED = 1
IGNORE_YAW = 0x400 | 0x800
IGNORE_ACCEL = 0x1C0
TAKEOFF = 22


async def _wait_ready(s: VehicleSession, timeout_s: float = 180.0) -> None:
    for msg_id, hz in ((32, STREAM_HZ), (31, STREAM_HZ), (1, 2.0), (24, 2.0), (193, 2.0)):
        await s.set_message_interval(msg_id, hz)
    deadline = time.monotonic() + timeout_s
    while estimator_waits(s.status, s.intake.position_age_s(time.monotonic())):
        if time.monotonic() > deadline:
            raise TimeoutError("autopilot not ready: " + "; ".join(
                estimator_waits(s.status, s.intake.position_age_s(time.monotonic()))))
        await asyncio.sleep(0.5)


async def _hold_until(s: VehicleSession, target, tol_m: float, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while math.dist(s.intake.state().position_m, target) > tol_m:
        if time.monotonic() > deadline:
            raise TimeoutError(f"did not reach {target} within {timeout_s:.0f} s")
        await asyncio.sleep(0.1)


def _send_target(s: VehicleSession, t_boot_ms: int, ref, accel: bool = True) -> None:
    sys_id, comp_id = s.target
    mask = IGNORE_YAW if accel else IGNORE_YAW | IGNORE_ACCEL
    s.send(s.mav.set_position_target_local_ned_encode(
        t_boot_ms, sys_id, comp_id, MAV_FRAME_LOCAL_NED, mask, *ref.position_m,
        *ref.velocity_m_s, *ref.acceleration_m_s2, 0.0, 0.0))


async def fly_anchor(url: str, profile_path: str, accel: bool = True, log=print) -> dict:
    profile = load_profile(profile_path)
    traj = profile.trajectory
    holder: dict = {}
    link = await open_link(url, component_id=MAV_COMP_ID_ONBOARD_COMPUTER,
                           on_message=lambda msg, _peer: holder["s"].handle(msg))
    s = holder["s"] = VehicleSession(link.send)
    s.start_heartbeat()
    restore: dict[str, float] = {}
    try:
        st = await s.wait_heartbeat(180.0)
        if st.flavor is not Flavor.ARDUPILOT:
            raise RuntimeError("the anchor flies ArduPilot's GUIDED controller")
        await _wait_ready(s)
        for name, value in RAISED.items():
            restore[name] = await s.read_param(name)
            await s.write_param(name, value, False)
        log(f"raised {RAISED} (were {restore})")
        await s.set_mode(Mode.OFFBOARD)  # GUIDED
        await s.arm(True)
        start = traj.sample(0.0).position_m
        await s.command(TAKEOFF, (0, 0, 0, 0, 0, 0, -start[2]))
        await _hold_until(s, (s.intake.state().position_m[0], s.intake.state().position_m[1],
                              start[2]), 0.5, 60.0)
        t_end = time.monotonic() + 30.0
        while math.dist(s.intake.state().position_m, start) > 0.2:  # go to the start
            _send_target(s, 0, traj.sample(0.0))
            if time.monotonic() > t_end:
                raise TimeoutError("did not reach the trajectory's start")
            await asyncio.sleep(1.0 / STREAM_HZ)
        log("tracking")
        rows = []
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) <= traj.duration_s:
            ref = traj.sample(t)
            _send_target(s, int(t * 1e3), ref, accel)
            state = s.intake.state()
            rows.append((t, ref.position_m, state.position_m))
            await asyncio.sleep(max(0.0, t0 + len(rows) / STREAM_HZ - time.monotonic()))
        await s.set_mode(Mode.LAND)
        await s.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not s.status.armed, 90.0)
    finally:
        for name, value in restore.items():
            try:
                await s.write_param(name, value, False)
            except TimeoutError as exc:
                log(f"could not restore {name}: {exc}")
        s.close()
        link.close()
    t = np.array([r[0] for r in rows])
    ref = np.array([r[1] for r in rows])
    pos = np.array([r[2] for r in rows])
    sc = metrics.tracking_score(t, ref, pos, profile.score.response_tolerance_m,
                                profile.score.response_hold_s)
    return {"profile": profile.name, "controller": "ardupilot_guided_position",
            "stream_hz": STREAM_HZ, "params": RAISED, "acceleration_targets": accel,
            "rmse_m": dict(zip("xyz", sc.rmse_m, strict=True)),
            "md_m": dict(zip("xyz", sc.md_m, strict=True)),
            "max_error_m": float(np.max(np.linalg.norm(pos - ref, axis=1)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", required=True, help="e.g. tcp://127.0.0.1:5760")
    ap.add_argument("--profile", required=True)
    ap.add_argument("--no-accel", action="store_true",
                    help="position and velocity targets only (acceleration ignored)")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args(argv)
    result = asyncio.run(fly_anchor(args.connect, args.profile, not args.no_accel))
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
