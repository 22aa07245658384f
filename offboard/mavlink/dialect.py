"""Flight modes as PX4 and ArduPilot Copter encode them in HEARTBEAT.custom_mode.

PX4 (``src/modules/commander/px4_custom_mode.h``): a union ``{u16 reserved; u8
main_mode; u8 sub_mode}``, main modes 1 MANUAL, 2 ALTCTL, 3 POSCTL, 4 AUTO (sub 2
TAKEOFF, 3 LOITER, 4 MISSION, 5 RTL, 6 LAND), 6 OFFBOARD; switched with
MAV_CMD_DO_SET_MODE (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 =
sub). ArduPilot Copter (``ArduCopter/mode.h``, ardupilotmega.xml's COPTER_MODE): the
mode number itself, STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9;
switched with MAV_CMD_DO_SET_MODE (param2 = number).

``Mode`` names what the companion asks for; ``OFFBOARD`` is PX4's OFFBOARD and
ArduPilot's GUIDED (the mode in which each accepts SET_ATTITUDE_TARGET body rates), and
``HOLD`` is PX4's AUTO.LOITER and ArduPilot's LOITER.
"""

from __future__ import annotations

from enum import Enum, StrEnum

from pymavlink.dialects.v20 import ardupilotmega as mavlink


class Flavor(StrEnum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"

    @classmethod
    def from_heartbeat(cls, autopilot: int) -> Flavor | None:
        return {mavlink.MAV_AUTOPILOT_PX4: cls.PX4,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: cls.ARDUPILOT}.get(autopilot)


class Mode(Enum):
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"
    OFFBOARD = "offboard"


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's custom_mode union as the 32-bit HEARTBEAT field."""
    return (main_mode << 16) | (sub_mode << 24)


# PX4's main/sub modes are px4_custom_mode.h's, not in MAVLink's XML: typed in here.
PX4_MODES: dict[Mode, tuple[int, int]] = {
    Mode.MANUAL: (1, 0), Mode.ALTCTL: (2, 0), Mode.POSCTL: (3, 0), Mode.TAKEOFF: (4, 2),
    Mode.HOLD: (4, 3), Mode.MISSION: (4, 4), Mode.RTL: (4, 5), Mode.LAND: (4, 6),
    Mode.OFFBOARD: (6, 0),
}
APM_MODES: dict[Mode, int] = {
    Mode.MANUAL: mavlink.COPTER_MODE_STABILIZE, Mode.ALTCTL: mavlink.COPTER_MODE_ALT_HOLD,
    Mode.MISSION: mavlink.COPTER_MODE_AUTO, Mode.OFFBOARD: mavlink.COPTER_MODE_GUIDED,
    Mode.HOLD: mavlink.COPTER_MODE_LOITER, Mode.RTL: mavlink.COPTER_MODE_RTL,
    Mode.LAND: mavlink.COPTER_MODE_LAND,
}
_PX4_MAIN_ONLY = {1: Mode.MANUAL, 2: Mode.ALTCTL, 3: Mode.POSCTL, 6: Mode.OFFBOARD}
_APM_BY_NUMBER = {v: k for k, v in APM_MODES.items()}


def decode_mode(flavor: Flavor, custom_mode: int) -> Mode | None:
    """The Mode a HEARTBEAT's custom_mode means, or None for one this project doesn't use."""
    if flavor is Flavor.ARDUPILOT:
        return _APM_BY_NUMBER.get(custom_mode)
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main in _PX4_MAIN_ONLY:
        return _PX4_MAIN_ONLY[main]
    for mode, (m, s) in PX4_MODES.items():
        if (m, s) == (main, sub):
            return mode
    return None


def set_mode_params(flavor: Flavor, mode: Mode) -> tuple[float, float, float]:
    """param1..3 of MAV_CMD_DO_SET_MODE that switch ``flavor`` to ``mode``."""
    if flavor is Flavor.ARDUPILOT:
        if mode not in APM_MODES:
            raise ValueError(f"ArduPilot Copter has no {mode.value} mode")
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(APM_MODES[mode]), 0.0
    main, sub = PX4_MODES[mode]
    return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
