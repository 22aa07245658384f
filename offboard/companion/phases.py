"""The flight's phases and the one table of the steps between them.

    CONNECT -> CHECKS -> PRIME -> ARM -> OFFBOARD -> TAKEOFF -> TRACK -> HOVER -> LAND -> DONE

(``CHECKS -> CHECKED`` for a dry run; on ArduPilot GUIDED is set in PRIME, before ARM:
``ARM -> TAKEOFF``) and the exits FAILSAFE, YIELDED, FAILED, ABORTED. Engaged by the pilot
(``fly --pilot-engaged``, ``offboard.companion.engage``), the vehicle is flying already:

    CONNECT -> CHECKS -> ENGAGE -> TRANSFER -> TRACK -> HOVER -> DONE (the autopilot's hold)

and a switch away from OFFBOARD / GUIDED in TRANSFER, TRACK or HOVER goes back to ENGAGE
(the pilot has it; switching back resumes where the track was left, with a new transfer).
Every step the sequence (``offboard.companion.flight.FlightManager``) may take is in
:data:`TRANSITIONS`; a terminal phase (:data:`ENDED`) is final.
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    CONNECT = "connect"
    CHECKS = "checks"
    PRIME = "prime"
    ARM = "arm"
    OFFBOARD = "offboard"
    ENGAGE = "engage"  # --pilot-engaged: streaming a hold, waiting for the pilot's switch
    TRANSFER = "transfer"  # --pilot-engaged: from where the vehicle is to the track
    TAKEOFF = "takeoff"
    TRACK = "track"
    HOVER = "hover"
    LAND = "land"
    DONE = "done"
    FAILSAFE = "failsafe"
    YIELDED = "yielded"
    FAILED = "failed"
    ABORTED = "aborted"
    CHECKED = "checked"  # a dry run (`offboard check`) that passed every pre-arm check


ENDED = (Phase.DONE, Phase.FAILSAFE, Phase.YIELDED, Phase.FAILED, Phase.ABORTED,
         Phase.CHECKED)
"""Terminal phases: once in one, nothing leaves it (``FlightManager._enter``)."""
_EXITS = frozenset({Phase.FAILSAFE, Phase.ABORTED, Phase.FAILED})
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    # from: every phase it may go to. FAILSAFE: the guard (stale telemetry, a stalled loop,
    # a geofence breach), the second and third Ctrl-C. ABORTED: the operator's stop (before
    # lift-off: no flight; in flight: only the envelope guard ends in ABORTED). FAILED: a
    # refused command or check. YIELDED: someone else's mode change while flying.
    Phase.CONNECT: frozenset({Phase.CHECKS, Phase.ABORTED, Phase.FAILSAFE}),
    Phase.CHECKS: frozenset({Phase.PRIME, Phase.CHECKED, Phase.ENGAGE}) | _EXITS,
    Phase.PRIME: frozenset({Phase.ARM}) | _EXITS,  # (ArduPilot: GUIDED is set in PRIME)
    Phase.ARM: frozenset({Phase.OFFBOARD, Phase.TAKEOFF}) | _EXITS,  # (PX4, ArduPilot)
    Phase.OFFBOARD: frozenset({Phase.TAKEOFF}) | _EXITS,
    Phase.TAKEOFF: frozenset({Phase.TRACK, Phase.HOVER, Phase.LAND, Phase.YIELDED}) | _EXITS,
    # pilot-engaged: ENGAGE until the pilot's switch; a switch away goes back to it
    Phase.ENGAGE: frozenset({Phase.TRANSFER}) | _EXITS,
    Phase.TRANSFER: frozenset({Phase.TRACK, Phase.HOVER, Phase.ENGAGE}) | _EXITS,
    Phase.TRACK: frozenset({Phase.HOVER, Phase.YIELDED, Phase.ENGAGE}) | _EXITS,
    # (a 2nd stop; pilot-engaged: DONE is the autopilot's hold at the end)
    Phase.HOVER: frozenset({Phase.HOVER, Phase.LAND, Phase.YIELDED, Phase.ENGAGE,
                            Phase.DONE}) | _EXITS,
    Phase.LAND: frozenset({Phase.DONE, Phase.FAILED, Phase.FAILSAFE}),
    **{end: frozenset() for end in (Phase.DONE, Phase.FAILSAFE, Phase.YIELDED, Phase.FAILED,
                                     Phase.ABORTED, Phase.CHECKED)},
}
"""The sequence's transitions: ``_enter`` allows nothing else. A step forward that the table
does not list ends the flight instead (FAILED: streaming stops, the autopilot's hold if
armed, FlightEnded); an exit (FAILSAFE, ABORTED, FAILED, YIELDED) is never blocked: one
the table does not list is logged as unexpected and taken."""


def unexpected_steps(transitions) -> list[tuple[str, str]]:
    """The steps of a flight's ``transitions`` ((t, phase, why) from CONNECT on, as the
    summary has them) that :data:`TRANSITIONS` does not have."""
    bad = []
    prev = Phase.CONNECT
    for _, name, _ in transitions:
        phase = Phase(name)
        if phase not in TRANSITIONS[prev]:
            bad.append((prev.value, phase.value))
        prev = phase
    return bad


PRE_ARM = (Phase.CONNECT, Phase.CHECKS)
"""Nothing armed, nothing streamed for the flight: the operator's stop ends the wait."""
FLYING = (Phase.OFFBOARD, Phase.TAKEOFF, Phase.TRANSFER, Phase.TRACK, Phase.HOVER)


class FlightEnded(Exception):
    """The flight reached a terminal phase while the sequence went on (a failsafe, a yield
    or the operator from another task): the sequence stops where it is, and nothing in it
    arms, switches mode or streams again."""


class FlightError(RuntimeError):
    """A flight that could not start or had to stop; ``phase`` says where."""

    def __init__(self, phase: Phase, message: str) -> None:
        super().__init__(f"{phase.value}: {message}")
        self.phase = phase
