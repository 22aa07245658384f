"""PX4's own position controller (mc_pos_control) in OFFBOARD on a profile's trajectory:
the anchor that ``offboard fly`` is compared against on real PX4 SITL.

It flies what a user of PX4 alone would: SET_POSITION_TARGET_LOCAL_NED with position,
velocity and acceleration (feed-forward) targets and the reference heading, streamed at
50 Hz along the same reference, with the limits PX4's position controller applies in
OFFBOARD raised to their documented maxima for the flight (restored at the end, also
after a failure, a stop or a cancellation), and scores the TRACK part exactly as
``offboard fly`` does (``offboard.metrics`` on PX4's LOCAL_POSITION_NED, the reference
sampled at each sample's own time). ``--ramp-s 8`` lengthens the circle's speed ramps
so the controller can also be compared within its own limits.

    python tools/px4_anchor.py --connect udpin://127.0.0.1:14540 \\
        --profile mission_profiles/px4_sitl/circle_05g.toml [--ramp-s 8] [--no-accel] \\
        [--param NAME=VALUE ...] [--log-dir logs] [--json out/px4_anchor.json]

The same command flies ArduPilot's anchor (``tools/ardupilot_anchor.py``) when the
autopilot's HEARTBEAT says ArduPilot.

What PX4 does with the targets (PX4 main 752ecd3d1b, the SITL build of ../px4-sitl/):

- ``mavlink_receiver.cpp`` ``handle_message_set_position_target_local_ned``, MAV_FRAME_LOCAL_NED:
  every field whose type_mask bit is clear is taken, every other one is NaN; a set
  FORCE bit (512) with an acceleration is refused. So position + velocity + acceleration
  + yaw + yaw rate is type_mask 0. In OFFBOARD the setpoint is published as
  ``trajectory_setpoint`` directly: FlightModeManager runs no flight task there
  (``start_flight_task``), so nothing smooths or limits it before mc_pos_control.
- Heading: a NaN yaw (the ArduPilot anchor's 0xC00) makes ``PositionControl::update`` take
  the *current* heading as the yaw setpoint (``_yaw_sp = PX4_ISFINITE(_yaw_sp) ? _yaw_sp :
  _yaw``): no heading hold at all, the heading drifts with any yaw disturbance. The
  targets carry the reference heading and yaw rate instead.
- ``PositionControl`` uses them as feed-forward: velocity setpoint = velocity + MPC_XY_P
  (0.95) x position error, limited to MPC_XY_VEL_MAX keeping the position part first
  (``constrainXY``) and to MPC_Z_VEL_MAX_UP/DN; acceleration = acceleration + velocity
  PID (MPC_XY_VEL_P/I/D_ACC 1.8 / 0.4 / 0.2) on the unfiltered velocity (MPC_VEL_LP 0);
  tilt limited to MPC_TILTMAX_AIR; thrust = acceleration scaled by the hover thrust,
  vertical first within MPC_THR_MAX (horizontal keeps MPC_THR_XY_MARG only when the
  vertical saturates). It has no drag model: SIH's drag (SIH_KDV 1 N/(m/s) on 1 kg, 7
  m/s^2 at 7 m/s, 9.9 at 9.9) is met only by the velocity PID, i.e. by lag.

Raised (documented maxima in ``mc_pos_control/multicopter_position_control_limits_params.c``):
MPC_XY_VEL_MAX 12 -> 20 m/s, MPC_Z_VEL_MAX_UP 3 -> 8 m/s, MPC_Z_VEL_MAX_DN 1.5 -> 4 m/s,
MPC_TILTMAX_AIR 45 -> 89 deg (MAX_SAFE_TILT_DEG; level flight saturates the thrust
first, at about 60 deg with hover thrust 0.5), MPC_THR_MAX 1 (its maximum already:
written only if lower). Not raised: MPC_XY_CRUISE, MPC_ACC_HOR(_MAX), MPC_ACC_UP/DOWN_MAX,
MPC_JERK_AUTO/MAX, MPC_XY_ERR_MAX are read only by the flight tasks and GotoControl,
never on the OFFBOARD path (raising them only makes the final AUTO.LAND harsher; ``--param``
sets them to check); MPC_THR_XY_MARG is a priority, not a limit.

Take-off: OFFBOARD position targets from the ground, as PX4's ROS 2 example
(px4_ros_com ``offboard_control``: setpoints streamed from the ground, then OFFBOARD and
arm) and ``offboard fly`` do: targets at the launch point streamed 1.2 s, OFFBOARD, arm,
then ``offboard fly``'s climb leg (5 m/s,
4 m/s^2) held until PX4's smooth take-off (spool-up COM_SPOOLUP_TIME, MPC_TKO_RAMP_T) has
caught up. One mode and one stream from the ground to the landing; PX4's AUTO.TAKEOFF
would take an AMSL altitude, climb at MPC_TKO_SPEED, loiter, and need a second mode
switch with the stream already running. Landing: AUTO.LAND (MAV_CMD_DO_SET_MODE 1, 4, 6).

After the landing PX4 disarms and goes back to OFFBOARD by itself
(``UserModeIntention::onDisarm``: the last user mode that does not prevent arming; LAND
does), where without a setpoint stream its arming checks fail: HEARTBEAT says UNINIT,
with no STATUSTEXT saying why, and a next flight (this tool's or ``offboard fly``'s)
waits for readiness forever (measured on PX4 SITL). So the vehicle is left disarmed in
HOLD (AUTO.LOITER, the mode PX4 boots in), and a vehicle found disarmed in OFFBOARD is
switched to HOLD before the readiness wait.

During TRACK it records PX4's own setpoints (ATTITUDE_TARGET: attitude and thrust;
POSITION_TARGET_LOCAL_NED: the limited velocity setpoint and the acceleration demand,
feed-forward + PID) and reports in ``diagnostics`` how often each limit was reached and
how much acceleration the PID added along and across the direction of travel at cruise.

Measured on PX4 SITL (../px4-sitl/, SIH quad X; flights whose PX4 clock ran at >= 0.98 x
real time), RMSE x / y over TRACK: 0.5 g circle 2.04-2.13 / 1.81-1.96 m (3 s ramps) and
1.92-2.01 / 1.84-1.87 m (8 s), max error 3.8-4.0 m; 1 g circle 2.20-2.50 / 2.02-2.21 m
(3 s) and 2.09-2.11 / 2.10-2.13 m (8 s), max 4.1-4.9 m. At cruise the RMSE is the same
with either ramp (2.3-2.5 m at 0.5 g, 2.8-3.1 m at 1 g): not a transient but a steady lag,
2.5-3.0 m behind and 0.7-2.2 m inside the circle. With the limits raised none is reached
(tilt setpoint <= 45 / 57 deg, thrust <= 0.69 / 0.89, velocity setpoint <= 10.8 / 15.1
m/s); the velocity PID supplies 7.0-7.3 m/s^2 along the track against SIH's 7.0 of drag
at 0.5 g, 8.8-9.4 against 9.9 at 1 g. A linear model of the PositionControl cascade with
that drag (attitude loop ignored) gives 3.4 m of steady error at 0.5 g (2.8 m behind) and
3.9 m at 1 g, and 0.6 / 1.2 m without the drag. PX4's default limits (MPC_TILTMAX_AIR 45,
MPC_XY_VEL_MAX 12) bind on the 1 g circle: tilt at its limit in 31-37 % and the velocity
setpoint in 56-61 % of TRACK, RMSE 4.3-5.4 m (on a loaded host, 0.71-0.91 x real time).
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the repository's `tools` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from offboard.companion.flight import FlightOptions
from offboard.mavlink.dialect import Flavor, Mode
from offboard.trajectory import Hover, Trajectory
from offboard.trajectory.transfer import Transfer
from offboard.types import Reference, Vec3
from tools import ardupilot_anchor
from tools.anchor_common import (
    CRUISE_FRACTION,
    HOLD_FOREVER_S,
    MOVING_M_S,
    START_TOLERANCE_M,
    STREAM_HZ,
    TAKEOFF_ACCEL_M_S2,
    TAKEOFF_SPEED_M_S,
    AutopilotAnchor,
    Flight,
    ParamTarget,
    argument_parser,
    fly,
    load_anchor_profile,
    parse_param_overrides,
    request_streams,
    run,
)

LIMITS = (
    ParamTarget("MPC_XY_VEL_MAX", 20.0),  # bound of the velocity setpoint (before CRUISE)
    ParamTarget("MPC_Z_VEL_MAX_UP", 8.0),
    ParamTarget("MPC_Z_VEL_MAX_DN", 4.0),
    ParamTarget("MPC_TILTMAX_AIR", 89.0),
    ParamTarget("MPC_THR_MAX", 1.0),
)
PRIME_S = FlightOptions().prime_s  # targets streamed before OFFBOARD, as offboard fly
CLIMB_TIMEOUT_S = 30.0
MSG_ATTITUDE_TARGET = 83
MSG_POSITION_TARGET_LOCAL_NED = 85
TILT_AT_LIMIT_DEG = 0.5  # within this of MPC_TILTMAX_AIR: at the limit
THRUST_AT_LIMIT = 0.005  # within this of MPC_THR_MAX
VEL_AT_LIMIT_M_S = 0.05  # within this of MPC_XY_VEL_MAX


async def take_off(f: Flight, climb_m: Vec3, yaw: float) -> None:
    """Targets at the launch point, OFFBOARD, arm, the climb leg, held until there."""
    ground = f.state().position_m
    f.follow(Hover(ground, HOLD_FOREVER_S, yaw))
    await f.sleep(PRIME_S)
    await f.enter_mode(Mode.OFFBOARD)
    await f.arm()
    await f.fly_leg(Transfer(ground, climb_m, TAKEOFF_SPEED_M_S, TAKEOFF_ACCEL_M_S2, yaw))
    await f.settle_at(climb_m, yaw, START_TOLERANCE_M, CLIMB_TIMEOUT_S,
                      "PX4's take-off to the start altitude")


def _tilt_rad(q: Sequence[float]) -> float:
    """Angle between body z and world z of the rotation ``q`` = [w, x, y, z]."""
    w, x, y, z = q
    n = w * w + x * x + y * y + z * z
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y) / n)))


def limit_summary(attitude_sp: Sequence[tuple[float, float, float]],
                  position_sp: Sequence[tuple[float, Vec3, Vec3]],
                  ref_at: Callable[[float], Reference], tilt_max_deg: float,
                  thrust_max: float, vel_xy_max_m_s: float,
                  drag_1_s: float | None = None) -> dict:
    """How PX4's position controller met its limits during TRACK.

    attitude_sp: (t, tilt [rad], collective thrust 0..1) of its attitude setpoints;
    position_sp: (t, velocity setpoint [m/s], acceleration demand [m/s^2]) of its
        ``vehicle_local_position_setpoint`` (velocity after its limits; acceleration =
        feed-forward + velocity PID, before the tilt and thrust limits);
    ref_at: the reference at a local time t; drag_1_s: linear drag per unit mass [1/s].

    ``*_at_limit_fraction``: the share of samples at the limit. At cruise (reference
    speed >= CRUISE_FRACTION of its peak): ``cruise_pid_acc_along_m_s2`` /
    ``_across_m_s2`` the mean of the demand beyond the feed-forward along the direction
    of travel / to its right, and ``cruise_drag_m_s2`` the drag to be met there."""
    out: dict = {}
    if attitude_sp:
        tilt = np.degrees([a[1] for a in attitude_sp])
        thrust = np.array([a[2] for a in attitude_sp])
        out.update(tilt_sp_max_deg=float(tilt.max()),
                   tilt_at_limit_fraction=float(np.mean(tilt >= tilt_max_deg
                                                        - TILT_AT_LIMIT_DEG)),
                   thrust_sp_max=float(thrust.max()),
                   thrust_at_limit_fraction=float(np.mean(thrust >= thrust_max
                                                          - THRUST_AT_LIMIT)))
    rows = [(t, v, a) for t, v, a in position_sp if all(map(math.isfinite, (*v, *a)))]
    if rows:
        v_sp = np.array([r[1] for r in rows])[:, :2]
        a_sp = np.array([r[2] for r in rows])[:, :2]
        refs = [ref_at(r[0]) for r in rows]
        v_ref = np.array([r.velocity_m_s for r in refs])[:, :2]
        a_ref = np.array([r.acceleration_m_s2 for r in refs])[:, :2]
        vxy = np.linalg.norm(v_sp, axis=1)
        out.update(vel_sp_xy_max_m_s=float(vxy.max()),
                   vel_at_limit_fraction=float(np.mean(vxy >= vel_xy_max_m_s
                                                       - VEL_AT_LIMIT_M_S)),
                   acc_sp_xy_max_m_s2=float(np.linalg.norm(a_sp, axis=1).max()))
        speed = np.linalg.norm(v_ref, axis=1)
        cruise = (speed >= CRUISE_FRACTION * speed.max()) & (speed > MOVING_M_S)
        if np.any(cruise):
            along = v_ref[cruise] / speed[cruise, None]
            right = np.stack([-along[:, 1], along[:, 0]], axis=1)
            pid = (a_sp - a_ref)[cruise]
            out.update(cruise_pid_acc_along_m_s2=float(np.mean(np.sum(pid * along, axis=1))),
                       cruise_pid_acc_across_m_s2=float(np.mean(np.sum(pid * right, axis=1))))
            if drag_1_s is not None:
                out["cruise_drag_m_s2"] = float(drag_1_s * np.mean(speed[cruise]))
    return out


class PX4Limits:
    """PX4's setpoints during TRACK, against the limits in force (:func:`limit_summary`)."""

    def __init__(self) -> None:
        self.attitude_sp: list[tuple[float, float, float]] = []
        self.position_sp: list[tuple[float, Vec3, Vec3]] = []
        self.params: dict[str, float | None] = {}

    async def prepare(self, f: Flight) -> None:
        await request_streams(f.session, {MSG_ATTITUDE_TARGET: STREAM_HZ,
                                          MSG_POSITION_TARGET_LOCAL_NED: STREAM_HZ}, f.log)
        for name in ("MPC_TILTMAX_AIR", "MPC_THR_MAX", "MPC_XY_VEL_MAX", "MPC_THR_HOVER",
                     "SIH_KDV", "SIH_MASS"):  # SIH_*: PX4's simulator only
            self.params[name] = None
            with contextlib.suppress(TimeoutError):
                self.params[name] = (await f.read_param(name))[0]

    def on_message(self, msg, t_local_s: float) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE_TARGET":
            self.attitude_sp.append((t_local_s, _tilt_rad(msg.q), msg.thrust))
        elif kind == "POSITION_TARGET_LOCAL_NED":
            self.position_sp.append((t_local_s, (msg.vx, msg.vy, msg.vz),
                                     (msg.afx, msg.afy, msg.afz)))

    def summary(self, trajectory: Trajectory, t0_s: float) -> dict:
        p = self.params
        kdv, mass = p.get("SIH_KDV"), p.get("SIH_MASS")
        out = limit_summary(self.attitude_sp, self.position_sp,
                            lambda t: trajectory.sample(t - t0_s),
                            p["MPC_TILTMAX_AIR"], p["MPC_THR_MAX"], p["MPC_XY_VEL_MAX"],
                            kdv / mass if kdv is not None and mass else None)
        out["params"] = dict(p)
        return out


PX4 = AutopilotAnchor("px4_offboard_position", LIMITS, yaw=True, take_off=take_off,
                      diagnostics=PX4Limits, rest_mode=Mode.HOLD)


async def fly_anchor(url: str, profile_path: str, ramp_s: float | None = None,
                     accel: bool = True, extra_params=(), stop=None,
                     log_dir: str | None = None, log=print) -> dict:
    """One anchor flight on PX4 (or ArduPilot, by its HEARTBEAT); the summary
    (``tools/anchor_common.fly``: md_m, rmse_m, max_error_m, result, params_changed ...)."""
    profile = load_anchor_profile(profile_path, ramp_s)
    return await fly(url, profile, {Flavor.PX4: PX4, Flavor.ARDUPILOT: ardupilot_anchor.ARDUPILOT},
                     accel, extra_params, stop, log_dir, log)


def main(argv: list[str] | None = None) -> int:
    args = argument_parser(__doc__.split("\n\n")[0], "udpin://127.0.0.1:14540").parse_args(argv)
    extra = parse_param_overrides(args.param)
    return run(lambda stop: fly_anchor(args.connect, args.profile, args.ramp_s,
                                       not args.no_accel, extra, stop, args.log_dir), args.json)


if __name__ == "__main__":
    sys.exit(main())
