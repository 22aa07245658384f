"""The companion's mission server: the MAVLink mission protocol served as its own component.

The companion answers as MAV_COMP_ID_ONBOARD_COMPUTER (191) of its system, next to the
autopilot's own mission server (component 1), so a ground station uploads the trajectory
the companion is to fly with the tools it already has (QGC, MAVProxy ``wp``, MAVSDK
mission_raw, ``offboard upload``). Only messages addressed to exactly our system and
component are served: a broadcast (component 0) is left to the autopilot.

Protocol (mavlink-devguide ``en/services/mission.md``, "Upload a Mission", "Download",
"Clear", "Canceling", "Timeouts and Retries"):

- upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..count-1), each answered by
  MISSION_ITEM_INT (legacy MISSION_ITEM accepted, its float x/y encoded as INT items
  are) -> MISSION_ACK. An item not answered within ``item_timeout_s`` (spec: 250 ms for
  mission items) is re-requested, at most ``max_retries`` (spec: 5) times; then the
  upload is cancelled with MISSION_ACK MAV_MISSION_OPERATION_CANCELLED. An item ahead
  of the expected one is dropped and the expected one re-requested (as many times, then
  MAV_MISSION_INVALID_SEQUENCE); a repeat of one already received is ignored (it is the
  answer to a re-request that crossed the item). COUNT 0 clears the mission.
- the received items are staged; only when the last one is in and ``validate`` accepts
  them do they replace the mission (one assignment of a tuple, so readers never see a
  mix); a rejection is a STATUSTEXT with the reason followed by MISSION_ACK with the
  validator's MAV_MISSION_RESULT; an interruption or rejection leaves the mission as it was.
- download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or legacy
  MISSION_REQUEST) -> MISSION_ITEM_INT; the ground station's MISSION_ACK ends it. Items
  come from a snapshot taken at REQUEST_LIST, so a swap mid-download cannot mix missions.
- MISSION_CLEAR_ALL -> clear, MISSION_ACK ACCEPTED.
- COMMAND_LONG / COMMAND_INT MAV_CMD_MISSION_START (300) addressed to us -> COMMAND_ACK
  (ACCEPTED with a mission, DENIED without) and ``on_start(first, last)``.

Who may change the mission: senders in ``allowed_systems`` only (others get
MAV_MISSION_DENIED, with a STATUSTEXT); with ``require_signed``, only MAVLink 2 frames
whose signature the link's codec verified (``msg.get_signed()``); the codec already drops
unsigned frames unless its ``allow_unsigned`` callback lets some through, and this check
keeps mission traffic signed even then. While ``flying`` (set by the app) uploads and
clears are refused with MAV_MISSION_DENIED unless ``allow_upload_in_flight``.

The server is transport-agnostic: ``handle(msg, peer)`` takes what the link decodes (it
has the ``on_message`` signature) and ``send(msg, peer)`` is the link's; timers use the
running event loop's ``call_later``.
"""

from __future__ import annotations

import asyncio
import logging
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.plan_import import (
    KNOWN_FRAMES,
    MissionItem,
    NedPath,
    PlanError,
    encode_xy,
    to_ned,
)

MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_MISSION_TYPE_MISSION = 0
MAV_MISSION_TYPE_ALL = 255
MAV_CMD_MISSION_START = 300
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
STATUSTEXT_LEN = 50
GCS_SYSTEM_ID = 255  # QGC's and MAVProxy's default system id
log = logging.getLogger(__name__)


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT (common.xml)."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15

    @classmethod
    def name_of(cls, code: int) -> str:
        try:
            return f"MAV_MISSION_{cls(code).name}"
        except ValueError:
            return f"MAV_MISSION_RESULT {code}"


Items = tuple[MissionItem, ...]
Validator = Callable[[Items], tuple[int, str]]
"""``validate(items) -> (MAV_MISSION_RESULT, reason)``; ACCEPTED (0) lets the items in."""
Send = Callable[[Any, Any], object]


@dataclass(frozen=True)
class MissionServerConfig:
    """How the companion serves missions (times in s)."""

    system_id: int = 1  # the vehicle's system id (ours, as the companion)
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    allowed_systems: frozenset[int] = frozenset({GCS_SYSTEM_ID})  # ground stations
    require_signed: bool = False  # only signed MAVLink 2 frames may change the mission
    allow_upload_in_flight: bool = False
    max_items: int = 1000  # more: MAV_MISSION_NO_SPACE
    item_timeout_s: float = 0.25  # re-request an item after this (spec: 250 ms)
    max_retries: int = 5  # re-requests of one item before cancelling (spec: 5)

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255 or not 1 <= self.component_id <= 255:
            raise ValueError("system_id and component_id must be 1 .. 255")
        if not 0.01 <= self.item_timeout_s <= 60.0:
            raise ValueError(f"item_timeout_s {self.item_timeout_s} out of range (0.01 .. 60 s)")
        if not 0 <= self.max_retries <= 100:
            raise ValueError(f"max_retries {self.max_retries} out of range (0 .. 100)")
        if not 1 <= self.max_items <= 65535:
            raise ValueError(f"max_items {self.max_items} out of range (1 .. 65535)")
        object.__setattr__(self, "allowed_systems", frozenset(self.allowed_systems))


def item_from_message(msg: Any) -> MissionItem:
    """A MISSION_ITEM_INT, or a legacy MISSION_ITEM (float x/y, encoded here), as an item."""
    if msg.get_type() == "MISSION_ITEM":
        x, y = encode_xy(msg.frame, msg.command, msg.x, msg.y)
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                       msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z,
                       getattr(msg, "mission_type", 0))


def item_to_message(item: MissionItem, target_system: int, target_component: int):
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4, item.x, item.y,
        item.z, item.mission_type)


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


@dataclass
class _Upload:
    partner: tuple[int, int]  # (system, component) of the ground station
    peer: Any
    count: int
    staged: list[MissionItem] = field(default_factory=list)
    retries: int = 0
    timer: asyncio.TimerHandle | None = None

    @property
    def expected(self) -> int:
        return len(self.staged)


class MissionServer:
    """See the module docstring. ``flying`` is the app's to set; ``mission`` the accepted
    items (seq 0 is home); ``on_accepted(items)`` and ``on_start(first, last)`` are called
    in the event loop; :meth:`wait_accepted` / :meth:`wait_start` await the same."""

    def __init__(self, send: Send, config: MissionServerConfig | None = None, *,
                 validate: Validator | None = validate_path,
                 on_accepted: Callable[[Items], None] | None = None,
                 on_start: Callable[[int, int], None] | None = None) -> None:
        self.send = send
        self.config = config or MissionServerConfig()
        self.validate = validate
        self.on_accepted = on_accepted
        self.on_start = on_start
        self.flying = False
        self.allow_upload_in_flight = self.config.allow_upload_in_flight
        self._mission: Items = ()
        self._upload: _Upload | None = None
        self._downloads: dict[tuple[int, int], Items] = {}
        self._chunk_id = 0
        self.accepted_count = 0  # uploads accepted so far
        self.start_count = 0
        self.last_result: int | None = None  # MAV_MISSION_RESULT of the last upload
        self.last_reason = ""
        self._changed: asyncio.Event | None = None  # set (and dropped) on every count change
        self._start_args: tuple[int, int] = (0, 0)

    # -- state -----------------------------------------------------------------------------

    @property
    def mission(self) -> Items:
        return self._mission

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Replace the mission locally (e.g. one loaded from a file at start)."""
        self._mission = tuple(items)

    def close(self) -> None:
        """Stop timers; an upload in progress is dropped (the mission stays)."""
        self._abort_upload()

    async def wait_accepted(self, timeout_s: float | None = None,
                            since: int | None = None) -> Items:
        """The mission once more than ``since`` uploads (default: as many as now) have
        been accepted; raises TimeoutError. Pass a count taken earlier to not miss one
        accepted in between."""
        await self._wait_count("accepted_count", since, timeout_s)
        return self._mission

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
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return False
        if (getattr(msg, "target_system", None) != self.config.system_id
                or getattr(msg, "target_component", None) != self.config.component_id):
            return False
        if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command != MAV_CMD_MISSION_START:
            return False
        try:
            handler(self, msg, peer)
        except Exception:  # a bug here must not take the link's receive path down
            log.exception("mission server: handling %s failed", kind)
        return True

    def _sender(self, msg: Any) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _refusal(self, msg: Any, action: str) -> str | None:
        """Why ``msg`` may not change the mission, or None."""
        system, _ = self._sender(msg)
        if system not in self.config.allowed_systems:
            return f"mission {action} denied: system {system} is not an allowed ground station"
        if self.config.require_signed and not msg.get_signed():
            return f"mission {action} denied: unsigned message"
        if self.flying and not self.allow_upload_in_flight and action != "start":
            return f"mission {action} denied: vehicle is flying"
        return None

    def _on_count(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type != MAV_MISSION_TYPE_MISSION:
            self._ack(sender, peer, MissionResult.UNSUPPORTED, mission_type)
            return
        reason = self._refusal(msg, "upload")
        if reason is None and self._upload is not None and self._upload.partner != sender:
            reason = (f"mission upload denied: an upload from system {self._upload.partner[0]} "
                      "is in progress")
        if reason is not None:
            self._reject(sender, peer, MissionResult.DENIED, reason)
            return
        self._abort_upload()  # the same partner starting again restarts (as PX4 does)
        if msg.count > self.config.max_items:
            self._reject(sender, peer, MissionResult.NO_SPACE,
                         f"mission has {msg.count} items, at most {self.config.max_items} fit")
            return
        if msg.count == 0:  # the spec: an empty upload clears
            self._mission = ()
            self._finish_result(MissionResult.ACCEPTED, "")
            self._ack(sender, peer, MissionResult.ACCEPTED)
            return
        self._upload = _Upload(sender, peer, msg.count)
        log.info("mission upload of %d items from %d/%d", msg.count, *sender)
        self._request_next()

    def _on_item(self, msg: Any, peer: Any) -> None:
        up = self._upload
        if up is None or self._sender(msg) != up.partner:
            return  # late repeat of an item after the upload ended, or not our partner
        if getattr(msg, "mission_type", 0) != MAV_MISSION_TYPE_MISSION:
            return
        up.peer = peer
        if msg.seq < up.expected:
            return  # answer to a re-request that crossed the item: already have it
        if msg.seq > up.expected or msg.seq >= up.count:
            log.info("mission item %d out of sequence (expected %d)", msg.seq, up.expected)
            up.retries += 1
            if up.retries > self.config.max_retries:
                self._fail_upload(MissionResult.INVALID_SEQUENCE,
                                  f"mission upload: item {msg.seq} out of sequence, "
                                  f"expected {up.expected}")
            else:
                self._request_next()
            return
        up.staged.append(item_from_message(msg))
        up.retries = 0
        if up.expected < up.count:
            self._request_next()
        else:
            self._complete_upload()

    def _on_ack(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        if self._upload is not None and self._upload.partner == sender:
            log.info("mission upload cancelled by %d/%d (%s)", *sender,
                     MissionResult.name_of(msg.type))
            self._abort_upload()
        self._downloads.pop(sender, None)  # end of a download

    def _on_request_list(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type != MAV_MISSION_TYPE_MISSION:
            self._ack(sender, peer, MissionResult.UNSUPPORTED, mission_type)
            return
        self._downloads[sender] = self._mission
        self.send(mavlink.MAVLink_mission_count_message(sender[0], sender[1],
                                                        len(self._mission)), peer)

    def _on_request(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        if getattr(msg, "mission_type", 0) != MAV_MISSION_TYPE_MISSION:
            return
        items = self._downloads.get(sender, self._mission)
        if not 0 <= msg.seq < len(items):
            self._ack(sender, peer, MissionResult.INVALID_SEQUENCE)
            return
        # MISSION_REQUEST (deprecated) is answered with MISSION_ITEM_INT too (the spec)
        self.send(item_to_message(items[msg.seq], *sender), peer)

    def _on_clear(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        if getattr(msg, "mission_type", 0) not in (MAV_MISSION_TYPE_MISSION, MAV_MISSION_TYPE_ALL):
            self._ack(sender, peer, MissionResult.UNSUPPORTED, msg.mission_type)
            return
        reason = self._refusal(msg, "clear")
        if reason is not None:
            self._reject(sender, peer, MissionResult.DENIED, reason)
            return
        self._abort_upload()
        self._mission = ()
        self._ack(sender, peer, MissionResult.ACCEPTED, getattr(msg, "mission_type", 0))

    def _on_command(self, msg: Any, peer: Any) -> None:
        sender = self._sender(msg)
        reason = self._refusal(msg, "start")
        if reason is None and not self._mission:
            reason = "mission start denied: no mission"
        result = MAV_RESULT_ACCEPTED if reason is None else MAV_RESULT_DENIED
        if reason is not None:
            self._statustext(peer, reason, MAV_SEVERITY_WARNING)
        self.send(mavlink.MAVLink_command_ack_message(MAV_CMD_MISSION_START, result, 0, 0,
                                                      sender[0], sender[1]), peer)
        if reason is not None:
            return
        first, last = int(msg.param1), int(msg.param2)
        self.start_count += 1
        self._start_args = (first, last)
        self._notify()
        if self.on_start is not None:
            self.on_start(first, last)

    _HANDLERS: dict[str, Callable[[MissionServer, Any, Any], None]] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_ACK": _on_ack,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_CLEAR_ALL": _on_clear,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
    }

    # -- upload state machine ------------------------------------------------------------------

    def _request_next(self) -> None:
        up = self._upload
        assert up is not None
        self.send(mavlink.MAVLink_mission_request_int_message(
            up.partner[0], up.partner[1], up.expected, MAV_MISSION_TYPE_MISSION), up.peer)
        if up.timer is not None:
            up.timer.cancel()
        up.timer = asyncio.get_running_loop().call_later(self.config.item_timeout_s,
                                                         self._on_timeout, up)

    def _on_timeout(self, up: _Upload) -> None:
        if self._upload is not up:
            return
        up.retries += 1
        if up.retries > self.config.max_retries:
            self._fail_upload(MissionResult.OPERATION_CANCELLED,
                              f"mission upload timed out waiting for item {up.expected} "
                              f"of {up.count}")
            return
        log.info("mission item %d: no answer, re-requesting (%d/%d)", up.expected, up.retries,
                 self.config.max_retries)
        self._request_next()

    def _complete_upload(self) -> None:
        up = self._upload
        assert up is not None
        self._abort_upload()
        items = tuple(up.staged)
        code, reason = MissionResult.ACCEPTED, ""
        if self.validate is not None:
            try:
                code, reason = self.validate(items)
            except Exception as exc:
                log.exception("mission validator failed")
                code, reason = MissionResult.ERROR, f"validation failed: {exc}"
        if code != MissionResult.ACCEPTED:
            self._reject(up.partner, up.peer, int(code), reason or MissionResult.name_of(code))
            self._finish_result(int(code), reason)
            return
        self._mission = items  # the swap: one assignment, after everything checked out
        self.accepted_count += 1
        self._finish_result(MissionResult.ACCEPTED, "")
        self._ack(up.partner, up.peer, MissionResult.ACCEPTED)
        self._statustext(up.peer, f"mission accepted: {len(items)} items", MAV_SEVERITY_INFO)
        log.info("mission of %d items accepted", len(items))
        self._notify()
        if self.on_accepted is not None:
            self.on_accepted(items)

    def _fail_upload(self, code: int, reason: str) -> None:
        up = self._upload
        assert up is not None
        self._abort_upload()
        log.warning("%s", reason)
        self._reject(up.partner, up.peer, code, reason)
        self._finish_result(code, reason)

    def _abort_upload(self) -> None:
        if self._upload is not None and self._upload.timer is not None:
            self._upload.timer.cancel()
        self._upload = None

    def _finish_result(self, code: int, reason: str) -> None:
        self.last_result = int(code)
        self.last_reason = reason

    # -- send ------------------------------------------------------------------------------

    def _ack(self, to: tuple[int, int], peer: Any, code: int, mission_type: int = 0) -> None:
        self.send(mavlink.MAVLink_mission_ack_message(to[0], to[1], int(code), mission_type),
                  peer)

    def _reject(self, to: tuple[int, int], peer: Any, code: int, reason: str) -> None:
        """STATUSTEXT with the reason first, so the ground station has it with the ACK."""
        log.warning("mission: %s (%s)", reason, MissionResult.name_of(code))
        self._statustext(peer, reason, MAV_SEVERITY_ERROR)
        self._ack(to, peer, code)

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

