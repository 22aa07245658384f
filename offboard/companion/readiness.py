"""Is the autopilot ready for offboard flight? What the companion waits for at start-up.

A companion may start before the autopilot, while it boots, or long after. ArduPilot
sends no LOCAL_POSITION_NED until its EKF has an origin and a position (about 40 s after
an ArduCopter SITL start, measured: GPS fix at 10 s, origin at 20 s, EKF "using GPS" and
the first local position at 41.7 s, the SYS_STATUS pre-arm bit healthy at 42.5 s) and
refuses to arm before. PX4 likewise sends LOCAL_POSITION_NED only with a valid xy
position and velocity. :func:`estimator_waits` lists what is still missing, from the
messages both autopilots send:

- HEARTBEAT ``system_status`` past MAV_STATE_BOOT / CALIBRATING;
- LOCAL_POSITION_NED arriving (fresh);
- the estimator's own flags when it reports them: ArduPilot EKF_STATUS_REPORT (193,
  ``EKF_STATUS_FLAGS``), PX4 ESTIMATOR_STATUS (230, ``ESTIMATOR_STATUS_FLAGS``): attitude,
  horizontal and vertical velocity, a horizontal position (relative or absolute) and an
  absolute vertical position, and none of the flags that make the estimate unusable
  (constant-position mode, uninitialized, GPS glitch / accelerometer error);
- SYS_STATUS ``MAV_SYS_STATUS_PREARM_CHECK`` healthy when the autopilot reports it
  (ArduPilot: "armed, or the last pre-arm check passed"; PX4: arming allowed);
- a 3-D GPS fix (GPS_RAW_INT ``fix_type`` >= 3) when SYS_STATUS lists a GPS.

Pure: the caller passes the session's status and the position's age.
"""

from __future__ import annotations

from offboard.mavlink.dialect import Flavor

MAV_STATE_BOOT = 1
MAV_STATE_CALIBRATING = 2
PREARM_CHECK = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
SENSOR_GPS = 0x20  # MAV_SYS_STATUS_SENSOR_GPS
GPS_FIX_3D = 3
POSITION_FRESH_S = 0.5

# EKF_STATUS_FLAGS (ardupilotmega.xml) and ESTIMATOR_STATUS_FLAGS (common.xml) share the
# low bits; they differ above 512.
EST_ATTITUDE = 1
EST_VELOCITY_HORIZ = 2
EST_VELOCITY_VERT = 4
EST_POS_HORIZ_REL = 8
EST_POS_HORIZ_ABS = 16
EST_POS_VERT_ABS = 32
EST_CONST_POS_MODE = 128
_NEEDED = {"attitude": EST_ATTITUDE, "horizontal velocity": EST_VELOCITY_HORIZ,
           "vertical velocity": EST_VELOCITY_VERT, "vertical position": EST_POS_VERT_ABS}
_BAD = {
    Flavor.ARDUPILOT: {"constant-position mode": EST_CONST_POS_MODE,
                       "uninitialized": 1024, "GPS glitch": 32768},
    Flavor.PX4: {"constant-position mode": EST_CONST_POS_MODE, "GPS glitch": 1024,
                 "accelerometer error": 2048},
}
_ESTIMATOR_MESSAGE = {Flavor.ARDUPILOT: "EKF_STATUS_REPORT", Flavor.PX4: "ESTIMATOR_STATUS"}


def estimator_waits(status, position_age_s: float) -> list[str]:
    """What the autopilot described by ``status`` (a ``vehicle.AutopilotStatus``) still
    lacks for offboard flight; empty when ready. ``position_age_s``: how old the newest
    LOCAL_POSITION_NED is (inf when none came)."""
    waits = []
    if status.system_status in (0, MAV_STATE_BOOT, MAV_STATE_CALIBRATING):
        waits.append(f"autopilot booting (HEARTBEAT system_status {status.system_status})")
    if not position_age_s <= POSITION_FRESH_S:
        waits.append("LOCAL_POSITION_NED (no local position estimate yet)")
    flags = status.estimator_flags
    if flags is not None and status.flavor in _BAD:
        missing = [name for name, bit in _NEEDED.items() if not flags & bit]
        if not flags & (EST_POS_HORIZ_REL | EST_POS_HORIZ_ABS):
            missing.append("horizontal position")
        bad = [name for name, bit in _BAD[status.flavor].items() if flags & bit]
        if missing or bad:
            what = ", ".join([f"no {m}" for m in missing] + bad)
            waits.append(f"{_ESTIMATOR_MESSAGE[status.flavor]} flags {flags:#x}: {what}")
    present = status.sensors_present
    if present is not None:
        if present & PREARM_CHECK and status.sensors_enabled & PREARM_CHECK \
                and not status.sensors_health & PREARM_CHECK:
            waits.append("SYS_STATUS pre-arm checks not passing")
        if present & SENSOR_GPS and (status.gps_fix_type or 0) < GPS_FIX_3D:
            waits.append(f"GPS 3-D fix (GPS_RAW_INT fix_type {status.gps_fix_type})")
    return waits
