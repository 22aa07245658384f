"""Is the autopilot ready for offboard flight? What the companion waits for at start-up.

A companion may start before the autopilot, while it boots, or long after. ArduPilot
sends no LOCAL_POSITION_NED until its EKF has an origin and a position (about 40 s after
an ArduCopter SITL start, measured: GPS fix at 10 s, origin at 20 s, EKF "using GPS" and
the first local position at 41.7 s, the SYS_STATUS pre-arm bit healthy at 42.5 s) and
refuses to arm before. PX4 sends LOCAL_POSITION_NED whenever EKF2 publishes, valid or
not (``streams/LOCAL_POSITION_NED.hpp``), so there only its flags tell. Each autopilot
is read as its own code defines readiness; :func:`estimator_waits` lists what is still
missing:

- HEARTBEAT ``system_status``. ArduPilot: past MAV_STATE_BOOT / CALIBRATING. PX4
  (``streams/HEARTBEAT.hpp``) has no BOOT state: STANDBY means commander's
  ``pre_flight_checks_pass`` (``canArm`` in the current mode, re-run at 10 Hz), anything
  else disarmed is UNINIT, during boot and also long after it (seen after a landing),
  so UNINIT reads "PX4's pre-flight checks fail", and PX4 says why in STATUSTEXT when
  asked (MAV_CMD_RUN_PREARM_CHECKS, see ``FlightManager._wait_ready``);
- LOCAL_POSITION_NED arriving (fresh, by arrival time);
- the estimator's own flags: ArduPilot EKF_STATUS_REPORT (193, ``EKF_STATUS_FLAGS``),
  PX4 ESTIMATOR_STATUS (230, ``ESTIMATOR_STATUS_FLAGS``, EKF2 ``get_ekf_soln_status``):
  attitude, horizontal and vertical velocity, a horizontal position (relative or
  absolute) and an absolute vertical position, and none of the flags that make the
  estimate unusable. ArduPilot: constant-position mode, uninitialized, GPS glitch. PX4:
  GPS glitch, accelerometer error, and no horizontal aiding (PRED_POS_HORIZ_REL, 256,
  EKF2's ``isHorizontalAidingActive``); not CONST_POS_MODE, which EKF2 also sets while
  the vehicle is at rest (``fake_pos || valid_fake_pos || vehicle_at_rest``: 0x3ff on the
  ground with a good GPS fix, measured on PX4 SITL), so on the ground it says nothing;
- SYS_STATUS ``MAV_SYS_STATUS_PREARM_CHECK`` healthy when the autopilot reports it
  present (ArduPilot: "armed, or the last pre-arm check passed"; PX4 never sets it
  present, its health bit is HEARTBEAT's STANDBY again);
- a 3-D GPS fix (GPS_RAW_INT ``fix_type`` >= 3) when SYS_STATUS lists a GPS.

Pure: the caller passes the session's status and the position's age.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink.dialect import Flavor, Mode

MAV_STATE_NAMES = {s: mavlink.enums["MAV_STATE"][s].name.removeprefix("MAV_STATE_")
                   for s in range(mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_ENUM_END)}
PX4_READY_STATES = (  # STANDBY (checks pass), ACTIVE / CRITICAL (armed)
    mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_ACTIVE, mavlink.MAV_STATE_CRITICAL)
POSITION_FRESH_S = 0.5

# ArduPilot EKF_STATUS_FLAGS (ardupilotmega.xml), PX4 ESTIMATOR_STATUS_FLAGS (common.xml)
_NEEDED = {
    Flavor.ARDUPILOT: {"attitude": mavlink.EKF_ATTITUDE,
                       "horizontal velocity": mavlink.EKF_VELOCITY_HORIZ,
                       "vertical velocity": mavlink.EKF_VELOCITY_VERT,
                       "vertical position": mavlink.EKF_POS_VERT_ABS},
    Flavor.PX4: {"attitude": mavlink.ESTIMATOR_ATTITUDE,
                 "horizontal velocity": mavlink.ESTIMATOR_VELOCITY_HORIZ,
                 "vertical velocity": mavlink.ESTIMATOR_VELOCITY_VERT,
                 "vertical position": mavlink.ESTIMATOR_POS_VERT_ABS,
                 "horizontal aiding": mavlink.ESTIMATOR_PRED_POS_HORIZ_REL},
}
_HORIZONTAL = {
    Flavor.ARDUPILOT: mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS,
    Flavor.PX4: mavlink.ESTIMATOR_POS_HORIZ_REL | mavlink.ESTIMATOR_POS_HORIZ_ABS,
}
_BAD = {
    Flavor.ARDUPILOT: {"constant-position mode": mavlink.EKF_CONST_POS_MODE,
                       "uninitialized": mavlink.EKF_UNINITIALIZED,
                       "GPS glitch": mavlink.EKF_GPS_GLITCHING},
    Flavor.PX4: {"GPS glitch": mavlink.ESTIMATOR_GPS_GLITCH,
                 "accelerometer error": mavlink.ESTIMATOR_ACCEL_ERROR},
}
_ESTIMATOR_MESSAGE = {Flavor.ARDUPILOT: "EKF_STATUS_REPORT", Flavor.PX4: "ESTIMATOR_STATUS"}


def px4_needs_our_stream(status) -> bool:
    """PX4, disarmed, in OFFBOARD: its pre-flight checks are ``canArm(OFFBOARD)``, which
    needs a fresh offboard setpoint stream (``modeCheck.cpp``: "No offboard signal", an
    event without STATUSTEXT), ours, so they cannot pass before we stream and UNINIT
    says nothing else. PX4 ends a flight there: LAND prevents arming, so commander's
    ``UserModeIntention`` keeps the mode before it (OFFBOARD) as the one after disarming
    (measured: UNINIT, mode OFFBOARD after our landing). The companion then streams idle
    setpoints (zero rates, zero thrust: PX4 applies none while disarmed) while it waits,
    so that PX4's checks, and their STANDBY, mean what they mean in any other mode."""
    return (status.flavor is Flavor.PX4 and not status.armed
            and status.mode is Mode.OFFBOARD)


def estimator_waits(status, position_age_s: float) -> list[str]:
    """What the autopilot described by ``status`` (a ``vehicle.AutopilotStatus``) still
    lacks for offboard flight; empty when ready. ``position_age_s``: how old the newest
    LOCAL_POSITION_NED is (inf when none came)."""
    waits = []
    if status.flavor is Flavor.PX4:
        if status.system_status == mavlink.MAV_STATE_CALIBRATING:
            waits.append("PX4 calibrating (HEARTBEAT system_status CALIBRATING)")
        elif status.system_status not in PX4_READY_STATES:
            waits.append("PX4 pre-flight checks failing (HEARTBEAT system_status "
                         f"{MAV_STATE_NAMES.get(status.system_status, status.system_status)})")
    elif status.system_status in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT,
                                  mavlink.MAV_STATE_CALIBRATING):
        waits.append(f"autopilot booting (HEARTBEAT system_status {status.system_status})")
    if not position_age_s <= POSITION_FRESH_S:
        waits.append("LOCAL_POSITION_NED (no local position estimate yet)")
    flags = status.estimator_flags
    if flags is not None and status.flavor in _BAD:
        missing = [name for name, bit in _NEEDED[status.flavor].items() if not flags & bit]
        if not flags & _HORIZONTAL[status.flavor]:
            missing.append("horizontal position")
        bad = [name for name, bit in _BAD[status.flavor].items() if flags & bit]
        if missing or bad:
            what = ", ".join([f"no {m}" for m in missing] + bad)
            waits.append(f"{_ESTIMATOR_MESSAGE[status.flavor]} flags {flags:#x}: {what}")
    present = status.sensors_present
    if present is not None:
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if present & prearm and status.sensors_enabled & prearm \
                and not status.sensors_health & prearm:
            waits.append("SYS_STATUS pre-arm checks not passing")
        if present & mavlink.MAV_SYS_STATUS_SENSOR_GPS \
                and (status.gps_fix_type or 0) < mavlink.GPS_FIX_TYPE_3D_FIX:
            waits.append(f"GPS 3-D fix (GPS_RAW_INT fix_type {status.gps_fix_type})")
    return waits
