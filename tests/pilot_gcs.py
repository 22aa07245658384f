"""A pilot's ground station on the plant's port, as its own process (a pilot's RC switch or
QGC is not in the companion's process: a pymavlink parser in a thread beside the flight
takes the companion's interpreter lock, and on a loaded machine its loop falls behind).

    python -m tests.pilot_gcs PORT FLAVOR ACTION...

ACTION: ``takeoff:HEIGHT_M`` (ArduPilot: GUIDED first; arm, MAV_CMD_NAV_TAKEOFF, climb,
then the autopilot's hold), ``mode:NAME`` (an ``offboard.mavlink.dialect.Mode`` value),
``state``; after each, the mode and the height above home as a JSON line (``error`` when
the action was not accepted). Without actions they are read from stdin, one per line.
"""

from __future__ import annotations

import json
import math
import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink.dialect import Flavor, Mode, set_mode_params


class Pilot:
    def __init__(self, port: int, flavor: str) -> None:
        self.flavor = Flavor.PX4 if flavor == "px4" else Flavor.ARDUPILOT
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255)
        deadline = time.monotonic() + 10.0
        while True:  # (the plant learns where we are from our HEARTBEAT)
            self.m.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                      0, 0, 0)
            if self.m.wait_heartbeat(timeout=0.5) is not None:
                break
            assert time.monotonic() < deadline, "no HEARTBEAT from the plant"
        # its position at 10 Hz (ArduPilot streams only what a link asks for)
        assert self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000) == 0

    def command(self, command: int, *params: float) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        for _ in range(5):
            self.m.mav.command_long_send(1, 1, command, 0, *p)
            ack = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            if ack is not None and ack.command == command:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def set_mode(self, mode: Mode) -> None:
        result = self.command(mavlink.MAV_CMD_DO_SET_MODE, *set_mode_params(self.flavor, mode))
        assert result == mavlink.MAV_RESULT_ACCEPTED, (mode, result)

    def take_off(self, height_m: float) -> None:
        if self.flavor is Flavor.ARDUPILOT:
            self.set_mode(Mode.OFFBOARD)  # GUIDED: ArduCopter takes off from a GCS there
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        nan = math.nan
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan,
                            height_m) == 0  # (the plant's home is at 0 m AMSL)
        deadline = time.monotonic() + 20.0
        while self.altitude_m() < height_m - 0.2:
            assert time.monotonic() < deadline, "the pilot's take-off did not climb"
        self.set_mode(Mode.HOLD)

    def _latest(self, kind: str, timeout_s: float = 2.0):
        """The next ``kind`` after what is queued now (the socket holds older ones)."""
        while self.m.recv_match(blocking=False) is not None:
            pass
        msg = self.m.recv_match(type=kind, blocking=True, timeout=timeout_s)
        assert msg is not None, f"no {kind} from the plant"
        return msg

    def altitude_m(self) -> float:
        return -self._latest("LOCAL_POSITION_NED").z

    def mode(self) -> str:
        return mavutil.mode_string_v10(self._latest("HEARTBEAT"))


def _do(pilot: Pilot, action: str) -> dict:
    kind, _, arg = action.partition(":")
    if kind == "takeoff":
        pilot.take_off(float(arg))
    elif kind == "mode":
        pilot.set_mode(Mode(arg))
    elif kind != "state":
        raise SystemExit(f"unknown action {action!r}")
    return {"mode": pilot.mode(), "altitude_m": pilot.altitude_m()}


def main(argv: list[str]) -> None:
    """The actions given, or (none given) one per line of stdin, each answered with a JSON
    line of the state after it (or ``{"error": ...}``): one ground station, one address,
    for a whole test (the plant keeps streaming to every address it learnt)."""
    pilot = Pilot(int(argv[0]), argv[1])
    actions = argv[2:] or (line.strip() for line in sys.stdin)
    for action in actions:
        try:
            out = _do(pilot, action)
        except AssertionError as exc:
            out = {"error": str(exc)}
        print(json.dumps(out), flush=True)
    pilot.m.close()


if __name__ == "__main__":
    main(sys.argv[1:])
