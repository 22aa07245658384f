"""Commands a ground station addresses to the companion, as QGroundControl users expect.

Served on the ground-station link (``--gcs-connect``) and on the vehicle link (a ground
station on the autopilot's telemetry radio reaches the companion through the autopilot's
routing), for COMMAND_LONG / COMMAND_INT whose target is this companion (its system id and
MAV_COMP_ID_ONBOARD_COMPUTER, 191):

- MAV_CMD_DO_PAUSE_CONTINUE (193): param1 0 pauses (the reference slows along its own
  path and holds where it stops, the vehicle under our control:
  :class:`~offboard.trajectory.retime.Retimed`), 1 continues from there, re-timed, no jump.
- MAV_CMD_NAV_LAND (21): as the operator's Ctrl-C: brake to rest where the vehicle is,
  hover, land (before lift-off: no flight).
- MAV_CMD_NAV_RETURN_TO_LAUNCH (20): brake, fly back above the launch point at the
  current height, hover, land there.

Each is answered with COMMAND_ACK (ACCEPTED; TEMPORARILY_REJECTED when the flight is not
in a phase where it applies; DENIED for a ground station that is not allowed or an
unsigned command where signing is required; UNSUPPORTED for any other command addressed
to us) and a STATUSTEXT saying what happens, and logged. Mode changes on the autopilot
itself (a pilot's or the ground station's) are the flight manager's yield.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.server import statustext_messages

log = logging.getLogger(__name__)


class Refused(RuntimeError):
    """The command does not apply in the current phase (TEMPORARILY_REJECTED)."""


class Pilot(Protocol):
    """What the commands act on (the flight manager); each returns what it does, or raises
    :class:`Refused` saying why not now."""

    def pause(self) -> str: ...
    def resume(self) -> str: ...
    def ground_land(self) -> str: ...
    def ground_return(self) -> str: ...


@dataclass(frozen=True)
class GroundConfig:
    system_id: int = 1
    allowed_systems: frozenset[int] = frozenset({255})
    require_signed: bool = False


class GroundCommands:
    """See the module docstring. ``pilot`` may be set later (None: no flight yet)."""

    def __init__(self, send: Callable[[Any, Any], Any], config: GroundConfig,
                 pilot: Pilot | None = None, log_line: Callable[[str], None] = print) -> None:
        self.send = send
        self.config = config
        self.pilot = pilot
        self.log_line = log_line
        self.answered: list[tuple[int, int, str]] = []  # (command, MAV_RESULT, text)
        self._chunk_id = 0

    def handle(self, msg: Any, peer: Any = None, send: Callable[[Any, Any], Any] | None = None
               ) -> bool:
        """Serve ``msg`` if it is a command addressed to us; True when it was. ``send``
        overrides the reply path (the link ``msg`` came in on)."""
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            return False
        if (msg.target_system != self.config.system_id
                or msg.target_component != mavlink.MAV_COMP_ID_ONBOARD_COMPUTER):
            return False
        reply = send or self.send
        result, text = self._execute(msg)
        severity = (mavlink.MAV_SEVERITY_INFO if result == mavlink.MAV_RESULT_ACCEPTED
                    else mavlink.MAV_SEVERITY_WARNING)
        self.answered.append((msg.command, result, text))
        self.log_line(f"ground station {msg.get_srcSystem()}: command {msg.command}: {text}")
        self._chunk_id = self._chunk_id % 65535 + 1
        for m in statustext_messages(text, severity, self._chunk_id):
            reply(m, peer)
        reply(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()),
              peer)
        return True

    def _execute(self, msg: Any) -> tuple[int, str]:
        command = msg.command
        handlers: dict[int, Callable[[], str]] = {}
        if self.pilot is not None:
            p = self.pilot
            handlers = {mavlink.MAV_CMD_NAV_LAND: p.ground_land,
                        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: p.ground_return}
            if command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
                if msg.param1 not in (0.0, 1.0):
                    return mavlink.MAV_RESULT_DENIED, (f"pause/continue: param1 = {msg.param1:g}, "
                                                       "must be 0 (pause) or 1 (continue)")
                handlers[command] = p.pause if msg.param1 == 0.0 else p.resume
        if command not in (mavlink.MAV_CMD_DO_PAUSE_CONTINUE, mavlink.MAV_CMD_NAV_LAND,
                           mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            return mavlink.MAV_RESULT_UNSUPPORTED, f"offboard: command {command} not supported"
        system = msg.get_srcSystem()
        if system not in self.config.allowed_systems:
            return mavlink.MAV_RESULT_DENIED, (f"offboard: command denied: system {system} is "
                                               "not an allowed ground station")
        if self.config.require_signed and not msg.get_signed():
            return mavlink.MAV_RESULT_DENIED, "offboard: command denied: unsigned message"
        if self.pilot is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "offboard: no flight in progress"
        try:
            return mavlink.MAV_RESULT_ACCEPTED, "offboard: " + handlers[command]()
        except Refused as exc:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"offboard: {exc}"
