"""ArduPilot's own GUIDED position controller on a profile's trajectory: the anchor that
``offboard fly`` is compared against on real ArduCopter SITL.

It flies what a user of ArduPilot alone would: SET_POSITION_TARGET_LOCAL_NED with
position, velocity and acceleration targets (type_mask 0xC00: yaw and yaw rate ignored,
heading held) streamed at 50 Hz along the same reference, with ArduPilot's limits on
GUIDED position targets raised to their documented maxima (WPNAV_SPEED 2000 cm/s,
WPNAV_ACCEL 500 cm/s^2, ANGLE_MAX 8000 cdeg; the values before are restored at the end,
also after a failure or a stop), and scores the TRACK part exactly as ``offboard fly``
does (``offboard.metrics`` on the autopilot's LOCAL_POSITION_NED, the reference sampled at
each sample's own time). Take-off is ArduPilot's MAV_CMD_NAV_TAKEOFF, the transfer to the
start a smooth position-target leg held until the vehicle is there at rest, the landing
its LAND. What it shares with ``tools/px4_anchor.py`` is in ``tools/anchor_common.py``.

    python tools/ardupilot_anchor.py --connect tcp://127.0.0.1:5760 \\
        --profile mission_profiles/ardupilot_sitl/circle_05g.toml [--no-accel] \\
        [--ramp-s S] [--param NAME=VALUE] [--log-dir logs] [--json out/anchor.json]

Runs against any ArduCopter (SITL or real) with GUIDED; it waits for the EKF as the
companion does. Uses the project's MAVLink stack (``offboard.mavlink``,
``offboard.companion.vehicle``), not mavutil.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the repository's `tools` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from offboard.mavlink.dialect import Flavor, Mode
from offboard.types import Vec3
from tools.anchor_common import (
    AutopilotAnchor,
    Flight,
    ParamTarget,
    argument_parser,
    fly,
    load_anchor_profile,
    parse_param_overrides,
    run,
)

LIMITS = (ParamTarget("WPNAV_SPEED", 2000.0), ParamTarget("WPNAV_ACCEL", 500.0),
          ParamTarget("ANGLE_MAX", 8000.0))
MAV_CMD_NAV_TAKEOFF = 22
TAKEOFF_TOLERANCE_M = 0.5
TAKEOFF_TIMEOUT_S = 60.0


async def take_off(f: Flight, climb_m: Vec3, _yaw: float) -> None:
    """GUIDED, arm, MAV_CMD_NAV_TAKEOFF to the climb point's height above home."""
    await f.enter_mode(Mode.OFFBOARD)  # GUIDED
    await f.arm()
    await f.session.command(MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -climb_m[2]))
    await f.wait(lambda: abs(f.state().position_m[2] - climb_m[2]) <= TAKEOFF_TOLERANCE_M,
                 TAKEOFF_TIMEOUT_S, "take-off altitude")


ARDUPILOT = AutopilotAnchor("ardupilot_guided_position", LIMITS, yaw=False, take_off=take_off)


async def fly_anchor(url: str, profile_path: str, accel: bool = True, log=print,
                     ramp_s: float | None = None, extra_params=(), stop=None,
                     log_dir: str | None = None) -> dict:
    """One anchor flight on ArduPilot; the summary (``tools/anchor_common.fly``)."""
    profile = load_anchor_profile(profile_path, ramp_s)
    return await fly(url, profile, {Flavor.ARDUPILOT: ARDUPILOT}, accel, extra_params, stop,
                     log_dir, log)


def main(argv: list[str] | None = None) -> int:
    args = argument_parser(__doc__.split("\n\n")[0], "tcp://127.0.0.1:5760").parse_args(argv)
    extra = parse_param_overrides(args.param)
    return run(lambda stop: fly_anchor(args.connect, args.profile, not args.no_accel,
                                       ramp_s=args.ramp_s, extra_params=extra, stop=stop,
                                       log_dir=args.log_dir), args.json)


if __name__ == "__main__":
    sys.exit(main())
