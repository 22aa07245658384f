"""The companion's mission server: the MAVLink mission protocol served as its own component.

The companion answers as MAV_COMP_ID_ONBOARD_COMPUTER (191) of its system, next to the
autopilot's own mission server (component 1), so a ground station uploads the trajectory
the companion is to fly with the tools it already has (QGC, MAVProxy ``wp``, MAVSDK
mission_raw, ``offboard upload``). Only messages addressed to exactly our system and
component are served: a broadcast (component 0) is left to the autopilot.

The protocol itself (upload with re-requests, timeouts and cancel, download, clear, the
MISSION_ACK codes) is :class:`~offboard.mission.protocol.MissionProtocol`, the state
machine the bundled plant serves too; this module adds what the companion needs around
it:

- the received items replace the mission only when ``validate`` accepts them; a
  rejection is a STATUSTEXT with the reason followed by MISSION_ACK with the validator's
  MAV_MISSION_RESULT (every refusal of an upload or clear says why the same way); an
  interruption or rejection leaves the mission as it was. Only MAV_MISSION_TYPE_MISSION
  is served (fence and rally: MAV_MISSION_UNSUPPORTED).
- COMMAND_LONG / COMMAND_INT MAV_CMD_MISSION_START (300) addressed to us -> COMMAND_ACK
  (ACCEPTED with a mission, DENIED without) and ``on_start(first, last)``.

Who may change the mission: senders in ``allowed_systems`` only (others get
MAV_MISSION_DENIED, with a STATUSTEXT); with ``require_signed``, only MAVLink 2 frames
whose signature the link's codec verified (``msg.get_signed()``); the codec already drops
unsigned frames unless its ``allow_unsigned`` callback lets some through, and this check
keeps mission traffic signed even then. While ``flying`` (set by the app) uploads and
clears are refused with MAV_MISSION_DENIED unless ``allow_upload_in_flight``.

The server is transport-agnostic: ``handle(msg, peer)`` takes what the link decodes (it
has the ``on_message`` signature) and ``send(msg, peer)`` is the link's; the protocol's
deadlines are on ``time.monotonic()``, served by the running event loop's ``call_later``.
"""

from __future__ import annotations

import asyncio
import logging
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.plan_import import (
    KNOWN_FRAMES,
    MissionItem,
    NedPath,
    PlanError,
    to_ned,
)
from offboard.mission.protocol import (
    MAV_MISSION_TYPE_MISSION,
    SERVED,
    Items,
    MissionProtocol,
    MissionResult,
    ProtocolConfig,
    Validator,
)

STATUSTEXT_LEN = 50  # STATUSTEXT.text is char[50]: a field length, no generated constant
GCS_SYSTEM_ID = 255  # QGC's and MAVProxy's default system id
log = logging.getLogger(__name__)


Send = Callable[[Any, Any], object]


@dataclass(frozen=True)
class MissionServerConfig:
    """How the companion serves missions (times in s)."""

    system_id: int = 1  # the vehicle's system id (ours, as the companion)
    component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    allowed_systems: frozenset[int] = frozenset({GCS_SYSTEM_ID})  # ground stations
    require_signed: bool = False  # only signed MAVLink 2 frames may change the mission
    allow_upload_in_flight: bool = False
    max_items: int = 1000  # more: MAV_MISSION_NO_SPACE
    item_timeout_s: float = 0.25  # re-request an item after this (spec: 250 ms)
    max_retries: int = 5  # re-requests of one item before cancelling (spec: 5)

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255 or not 1 <= self.component_id <= 255:
            raise ValueError("system_id and component_id must be 1 .. 255")
        object.__setattr__(self, "allowed_systems", frozenset(self.allowed_systems))
        self.protocol()  # checks the protocol's numbers

    def protocol(self) -> ProtocolConfig:
        """The protocol state machine's part: the flight plan only, items outside an
        upload ignored (a late repeat of the last item must not be told it failed)."""
        return ProtocolConfig(frozenset({MAV_MISSION_TYPE_MISSION}), self.max_items,
                              self.item_timeout_s, self.max_retries, idle_item_result=None)


def statustext_messages(text: str, severity: int, chunk_id: int) -> list:
    """STATUSTEXT messages carrying ``text``; longer than 50 bytes it is split into chunks
    with ``id`` = ``chunk_id`` (MAVLink 2 extension; the last chunk is shorter than 50)."""
    data = text.encode("utf-8", "replace")
    if len(data) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity, data)]
    chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return [mavlink.MAVLink_statustext_message(severity, c, chunk_id, k)
            for k, c in enumerate(chunks)]


def mission_id(items: Sequence[MissionItem]) -> int:
    """A 32-bit checksum of the mission (what MISSION_ACK/COUNT ``opaque_id`` would carry)."""
    return zlib.crc32(repr(tuple(items)).encode())


class MissionRejected(ValueError):
    """Raised by a path check: the mission is refused with ``result`` and the message."""

    def __init__(self, result: int, reason: str) -> None:
        super().__init__(reason)
        self.result = int(result)


def path_validator(check: Callable[[NedPath], None]) -> Validator:
    """A validator that runs :func:`validate_path`, then ``check(path)`` on the NED path
    (e.g. build the trajectory, check feasibility and geofence). ``check`` raises
    :class:`MissionRejected` for a chosen result, or ValueError (-> MAV_MISSION_INVALID)."""

    def validate(items: Items) -> tuple[int, str]:
        code, reason = validate_path(items)
        if code != MissionResult.ACCEPTED:
            return code, reason
        try:
            check(to_ned(items))
        except MissionRejected as exc:
            return exc.result, str(exc)
        except ValueError as exc:
            return MissionResult.INVALID, str(exc)
        return MissionResult.ACCEPTED, ""

    return validate


def validate_path(items: Items) -> tuple[int, str]:
    """Default validator: the items must make a path :func:`to_ned` can fly."""
    for item in items:
        if item.frame not in KNOWN_FRAMES:
            return MissionResult.UNSUPPORTED_FRAME, f"item {item.seq}: unknown frame {item.frame}"
    try:
        to_ned(items)
    except PlanError as exc:
        key = exc.key or ""
        code = (MissionResult.UNSUPPORTED if key.endswith(".command")
                else MissionResult.UNSUPPORTED_FRAME if key.endswith(".frame")
                else MissionResult.INVALID_PARAM2 if key.endswith(".param2")
                else MissionResult.INVALID_PARAM5_X if key.endswith(".x")
                else MissionResult.INVALID)
        return code, exc.message
    return MissionResult.ACCEPTED, ""


@dataclass
class FlightCheck:
    """The validator ``offboard fly --await-upload`` uses: an uploaded mission is accepted
    only if it makes a trajectory the vehicle can fly inside the fence.

    Steps and the MAV_MISSION_RESULT of each refusal (MAVLink has no "geofence" or
    "infeasible" code; these are the closest, and the STATUSTEXT says exactly why):
    :func:`validate_path` (UNSUPPORTED / UNSUPPORTED_FRAME / INVALID_PARAMx); a waypoint
    outside ``geofence`` -> INVALID_PARAM5_X (horizontal) or INVALID_PARAM7 (altitude),
    naming the item; building the min-snap trajectory (``trajectory_spec`` +
    ``build_trajectory`` under ``limits``) fails -> INVALID; the trajectory leaves the
    fence between waypoints (less its margin) -> INVALID_PARAM5_X; ``check_feasibility``
    (speed, acceleration, tilt, thrust against ``max_thrust_n``/``mass_kg``) -> INVALID.
    ``trajectory`` is the trajectory of the last accepted mission. ``frame`` gives the
    vehicle's :class:`~offboard.mission.plan_import.LocalFrame` (its estimator's origin
    and home), in which the waypoints, the fence check and the trajectory are placed;
    while it returns None (no GPS_GLOBAL_ORIGIN yet) an upload is refused (ERROR) with
    that reason. Without ``frame`` the plan's own home (item 0) is the origin.
    """

    limits: Any  # offboard.trajectory.Limits
    geofence: Any = None  # offboard.config.geofence.Geofence
    default_speed_m_s: float = 5.0
    max_thrust_n: float | None = None
    mass_kg: float | None = None
    yaw_mode: str = "velocity"
    trajectory: Any = None
    frame: Any = None  # Callable[[], LocalFrame | None]

    def __call__(self, items: Items) -> tuple[int, str]:
        from offboard.mission.plan_import import trajectory_spec
        from offboard.trajectory import build_trajectory, check_feasibility

        code, reason = validate_path(items)
        if code != MissionResult.ACCEPTED:
            return code, reason
        frame = None
        if self.frame is not None:
            frame = self.frame()
            if frame is None:
                return (MissionResult.ERROR, "the vehicle's position origin is not known yet "
                        "(no GPS_GLOBAL_ORIGIN from the autopilot): its waypoints cannot be "
                        "placed; upload again once the estimator has a position")
        path = to_ned(items, frame=frame)
        fence = self.geofence
        if fence is not None:
            for w in path.waypoints[1:]:
                why = fence.violation((w.north_m, w.east_m, w.down_m))
                if why is not None:
                    vertical = why.startswith(("down", "up"))
                    return (MissionResult.INVALID_PARAM7 if vertical
                            else MissionResult.INVALID_PARAM5_X,
                            f"item {w.seq} outside the geofence: {why}")
        try:
            spec = trajectory_spec(path, self.default_speed_m_s, self.yaw_mode)
            trajectory = build_trajectory(spec, "mission", self.limits)
        except (PlanError, ValueError) as exc:
            return MissionResult.INVALID, f"no trajectory: {exc}"
        if fence is not None:
            breach = fence.check_trajectory(trajectory)
            if breach is not None:
                return (MissionResult.INVALID_PARAM5_X,
                        f"trajectory leaves the geofence at t = {breach.t_s:.1f} s: "
                        f"{breach.reason}")
        thrust = ((self.max_thrust_n, self.mass_kg)
                  if self.max_thrust_n is not None and self.mass_kg is not None else (None, None))
        problems = check_feasibility(trajectory, self.limits, *thrust)
        if problems:
            return MissionResult.INVALID, "infeasible: " + "; ".join(problems)
        self.trajectory = trajectory
        return MissionResult.ACCEPTED, ""


class MissionServer:
    """See the module docstring. ``flying`` is the app's to set; ``mission`` the accepted
    items (seq 0 is home); ``on_accepted(items)`` and ``on_start(first, last)`` are called
    in the event loop; :meth:`wait_accepted` / :meth:`wait_start` await the same.
    ``protocol`` is the :class:`~offboard.mission.protocol.MissionProtocol` it runs."""

    def __init__(self, send: Send, config: MissionServerConfig | None = None, *,
                 validate: Validator | None = validate_path,
                 on_accepted: Callable[[Items], None] | None = None,
                 on_start: Callable[[int, int], None] | None = None) -> None:
        self.send = send
        self.config = config or MissionServerConfig()
        self.on_accepted = on_accepted
        self.on_start = on_start
        self.flying = False
        self.allow_upload_in_flight = self.config.allow_upload_in_flight
        self.protocol = MissionProtocol(send, time.monotonic, self.config.protocol(),
                                        validate=validate, authorize=self._refusal,
                                        on_reject=self._reject, on_accepted=self._accepted)
        self._timer: asyncio.TimerHandle | None = None
        self._chunk_id = 0
        self.accepted_count = 0  # uploads accepted so far
        self.start_count = 0
        self._changed: asyncio.Event | None = None  # set (and dropped) on every count change
        self._start_args: tuple[int, int] = (0, 0)

    # -- state -----------------------------------------------------------------------------

    @property
    def mission(self) -> Items:
        return self.protocol.mission()

    @property
    def uploading(self) -> bool:
        return self.protocol.uploading

    @property
    def validate(self) -> Validator | None:
        return self.protocol.validate

    @validate.setter
    def validate(self, validate: Validator | None) -> None:
        self.protocol.validate = validate

    @property
    def last_result(self) -> int | None:
        """MAV_MISSION_RESULT of the last upload (None before the first)."""
        return self.protocol.last_result

    @property
    def last_reason(self) -> str:
        return self.protocol.last_reason

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Replace the mission locally (e.g. one loaded from a file at start)."""
        self.protocol.set_mission(items)

    def close(self) -> None:
        """Stop timers; an upload in progress is dropped (the mission stays)."""
        self.protocol.cancel_uploads()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    async def wait_accepted(self, timeout_s: float | None = None,
                            since: int | None = None) -> Items:
        """The mission once more than ``since`` uploads (default: as many as now) have
        been accepted; raises TimeoutError. Pass a count taken earlier to not miss one
        accepted in between."""
        await self._wait_count("accepted_count", since, timeout_s)
        return self.mission

    async def wait_start(self, timeout_s: float | None = None,
                         since: int | None = None) -> tuple[int, int]:
        """(first, last) item of the MAV_CMD_MISSION_START accepted after ``since``
        (default: the number accepted now, i.e. the next one)."""
        await self._wait_count("start_count", since, timeout_s)
        return self._start_args

    async def _wait_count(self, name: str, since: int | None, timeout_s: float | None) -> None:
        base = getattr(self, name) if since is None else since
        async with asyncio.timeout(timeout_s):
            while getattr(self, name) <= base:
                if self._changed is None:
                    self._changed = asyncio.Event()
                await self._changed.wait()

    def _notify(self) -> None:
        if self._changed is not None:
            self._changed.set()
            self._changed = None

    # -- receive ---------------------------------------------------------------------------

    def handle(self, msg: Any, peer: Any = None) -> bool:
        """Serve ``msg`` if it is mission traffic addressed to us; True when it was."""
        kind = msg.get_type()
        command = kind in ("COMMAND_LONG", "COMMAND_INT")
        if kind not in SERVED and not command:
            return False
        if (getattr(msg, "target_system", None) != self.config.system_id
                or getattr(msg, "target_component", None) != self.config.component_id):
            return False
        if command and msg.command != mavlink.MAV_CMD_MISSION_START:
            return False
        try:
            if command:
                self._on_command(msg, peer)
            else:
                self.protocol.handle(msg, peer)
        except Exception:  # a bug here must not take the link's receive path down
            log.exception("mission server: handling %s failed", kind)
        self._arm_timer()
        return True

    def _refusal(self, msg: Any, action: str) -> str | None:
        """Why ``msg`` may not change the mission, or None."""
        system = msg.get_srcSystem()
        if system not in self.config.allowed_systems:
            return f"mission {action} denied: system {system} is not an allowed ground station"
        if self.config.require_signed and not msg.get_signed():
            return f"mission {action} denied: unsigned message"
        if self.flying and not self.allow_upload_in_flight and action != "start":
            return f"mission {action} denied: vehicle is flying"
        return None

    def _on_command(self, msg: Any, peer: Any) -> None:
        sender = msg.get_srcSystem(), msg.get_srcComponent()
        reason = self._refusal(msg, "start")
        if reason is None and not self.mission:
            reason = "mission start denied: no mission"
        result = mavlink.MAV_RESULT_ACCEPTED if reason is None else mavlink.MAV_RESULT_DENIED
        if reason is not None:
            self._statustext(peer, reason, mavlink.MAV_SEVERITY_WARNING)
        self.send(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_MISSION_START, result, 0, 0,
                                                      sender[0], sender[1]), peer)
        if reason is not None:
            return
        first, last = int(msg.param1), int(msg.param2)
        self.start_count += 1
        self._start_args = (first, last)
        self._notify()
        if self.on_start is not None:
            self.on_start(first, last)

    # -- the protocol's hooks and its timer --------------------------------------------------

    def _accepted(self, peer: Any, items: Items) -> None:
        self.accepted_count += 1
        self._statustext(peer, f"mission accepted: {len(items)} items",
                         mavlink.MAV_SEVERITY_INFO)
        self._notify()
        if self.on_accepted is not None:
            self.on_accepted(items)

    def _reject(self, peer: Any, code: int, reason: str) -> None:
        """STATUSTEXT with the reason first, so the ground station has it with the ACK."""
        log.warning("mission: %s (%s)", reason, MissionResult.name_of(code))
        self._statustext(peer, reason, mavlink.MAV_SEVERITY_ERROR)

    def _arm_timer(self) -> None:
        """One event-loop timer at the protocol's next deadline (none without one)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        deadline = self.protocol.next_deadline_s
        if deadline is not None:
            self._timer = asyncio.get_running_loop().call_later(
                max(0.0, deadline - time.monotonic()), self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        try:
            self.protocol.poll()
        except Exception:  # as in handle: never out of the event loop's callback
            log.exception("mission server: re-requesting failed")
        self._arm_timer()

    def _statustext(self, peer: Any, text: str, severity: int) -> None:
        self._chunk_id = self._chunk_id % 65535 + 1
        for m in statustext_messages(text, severity, self._chunk_id):
            self.send(m, peer)


async def open_mission_server(url: str, config: MissionServerConfig | None = None, *,
                              signing=None, also: Callable[[Any, Any], None] | None = None,
                              **kwargs: Any) -> tuple[MissionServer, Any]:
    """Open ``url`` as the companion (``config.system_id``/``component_id``) and serve
    missions on it; ``also(msg, peer)`` gets every message the server does not consume.
    ``kwargs`` go to :class:`MissionServer`. Returns (server, link)."""
    from offboard.mavlink import open_link

    config = config or MissionServerConfig()
    holder: dict[str, MissionServer] = {}

    def on_message(msg: Any, peer: Any) -> None:
        server = holder.get("s")
        if (server is None or not server.handle(msg, peer)) and also is not None:
            also(msg, peer)

    link = await open_link(url, system_id=config.system_id, component_id=config.component_id,
                           signing=signing, on_message=on_message)
    server = MissionServer(link.send, config, **kwargs)
    holder["s"] = server
    return server, link

