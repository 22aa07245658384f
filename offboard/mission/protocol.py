"""The vehicle side of the MAVLink mission protocol: one state machine, no transport, no clock.

Both servers of the project run this: the companion's :class:`~offboard.mission.server.
MissionServer` (asyncio, wall clock, validators, STATUSTEXT refusals) and the bundled
plant's autopilot (``sitl_plant.mavlink_link``, simulated time, mission/fence/rally).
What differs between them is configuration and hooks; the protocol is this file.

Protocol (mavlink-devguide ``en/services/mission.md``; where it leaves a choice, the
ArduPilot/PX4 behaviour named in the comment):

- upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..count-1), each answered by
  MISSION_ITEM_INT (legacy MISSION_ITEM accepted, its float x/y encoded as INT items
  are) -> MISSION_ACK ACCEPTED. A request not answered within ``item_timeout_s`` is
  re-sent, at most ``max_retries`` times; one more timeout cancels the upload with
  MISSION_ACK MAV_MISSION_OPERATION_CANCELLED ("Timeouts and Retries"). An item ahead of
  the expected one is dropped and the expected one re-requested ("Mission items must be
  received in order"); that counts as a retry, and after ``max_retries`` of them the
  upload ends with MAV_MISSION_INVALID_SEQUENCE. An item already received is ignored: it
  answers a re-request that crossed it (PX4 ignores it too; re-requesting would make
  every later item arrive twice). COUNT 0 clears; COUNT > ``max_items`` is
  MAV_MISSION_NO_SPACE. A COUNT from another sender while an upload of that type runs is
  MAV_MISSION_DENIED; the same sender starting again restarts (ArduPilot's
  ``cancel_upload``). A MISSION_ACK from the uploader cancels the upload ("Canceling
  Operations").
- the received items are staged; only when the last one is in and ``validate`` accepts
  them do they replace the mission (one assignment of a tuple); any error leaves the
  mission as it was ("Errors are considered unrecoverable ... the current state of the
  mission on the vehicle should be unaltered").
- download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or legacy
  MISSION_REQUEST, answered the same way: "Deprecated Types") -> MISSION_ITEM_INT; a seq
  outside the mission -> MAV_MISSION_INVALID_SEQUENCE; the ground station's MISSION_ACK
  ends it. Items come from a snapshot taken at REQUEST_LIST, so an upload that lands
  mid-download cannot mix two missions.
- MISSION_CLEAR_ALL -> clear (and drop an upload of that type), MISSION_ACK ACCEPTED;
  MAV_MISSION_TYPE_ALL clears every type served.
- mission types are stored and handled independently ("Mission Types"): one mission
  and at most one upload per type in ``mission_types``; anything of another type is
  answered MAV_MISSION_UNSUPPORTED (ArduPilot: no protocol for the type).
- every MISSION_ACK carries the ``mission_type`` of the operation it ends.

Hooks: ``send(msg, peer)`` transmits (``peer`` is whatever the caller passed with the
message it answers); ``clock()`` is the time [s] deadlines are kept in: the caller calls
:meth:`MissionProtocol.poll` at or after :attr:`MissionProtocol.next_deadline_s` (the
plant every loop pass in simulated time, the companion from an event-loop timer).
``authorize(msg, action)`` returns why a sender may not change the mission ("upload",
"clear") or None; ``validate(items)`` returns ``(MAV_MISSION_RESULT, reason)``;
``on_reject(peer, code, reason)`` is called just before a refusal's MISSION_ACK (the
companion sends the reason as STATUSTEXT first); ``on_accepted(peer, items)`` after the
ACK of an accepted upload. Messages are pymavlink's; addressing (which target ids are
ours) is the caller's.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.plan_import import MissionItem, encode_xy

# re-exported: the mission modules and their tests use these names
MAV_MISSION_TYPE_MISSION = mavlink.MAV_MISSION_TYPE_MISSION
MAV_MISSION_TYPE_FENCE = mavlink.MAV_MISSION_TYPE_FENCE
MAV_MISSION_TYPE_RALLY = mavlink.MAV_MISSION_TYPE_RALLY
MAV_MISSION_TYPE_ALL = mavlink.MAV_MISSION_TYPE_ALL
TYPE_NAMES = {MAV_MISSION_TYPE_MISSION: "mission", MAV_MISSION_TYPE_FENCE: "fence",
              MAV_MISSION_TYPE_RALLY: "rally"}
SERVED = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK",
                    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
                    "MISSION_CLEAR_ALL"})
"""The message types :meth:`MissionProtocol.handle` serves."""
log = logging.getLogger(__name__)


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT (common.xml)."""

    ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
    ERROR = mavlink.MAV_MISSION_ERROR
    UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
    NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
    INVALID = mavlink.MAV_MISSION_INVALID
    INVALID_PARAM1 = mavlink.MAV_MISSION_INVALID_PARAM1
    INVALID_PARAM2 = mavlink.MAV_MISSION_INVALID_PARAM2
    INVALID_PARAM3 = mavlink.MAV_MISSION_INVALID_PARAM3
    INVALID_PARAM4 = mavlink.MAV_MISSION_INVALID_PARAM4
    INVALID_PARAM5_X = mavlink.MAV_MISSION_INVALID_PARAM5_X
    INVALID_PARAM6_Y = mavlink.MAV_MISSION_INVALID_PARAM6_Y
    INVALID_PARAM7 = mavlink.MAV_MISSION_INVALID_PARAM7
    INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
    DENIED = mavlink.MAV_MISSION_DENIED
    OPERATION_CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED

    @classmethod
    def name_of(cls, code: int) -> str:
        try:
            return f"MAV_MISSION_{cls(code).name}"
        except ValueError:
            return f"MAV_MISSION_RESULT {code}"


Items = tuple[MissionItem, ...]
Partner = tuple[int, int]  # (system, component) of a ground station
Validator = Callable[[Items], tuple[int, str]]
"""``validate(items) -> (MAV_MISSION_RESULT, reason)``; ACCEPTED (0) lets the items in."""
Send = Callable[[Any, Any], object]
Authorize = Callable[[Any, str], "str | None"]
OnReject = Callable[[Any, int, str], None]


def type_name(mission_type: int) -> str:
    return TYPE_NAMES.get(mission_type, f"mission type {mission_type}")


def item_from_message(msg: Any) -> MissionItem:
    """A MISSION_ITEM_INT, or a legacy MISSION_ITEM (float x/y, encoded here), as an item."""
    if msg.get_type() == "MISSION_ITEM":
        x, y = encode_xy(msg.frame, msg.command, msg.x, msg.y)
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                       msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z,
                       getattr(msg, "mission_type", MAV_MISSION_TYPE_MISSION))


def item_to_message(item: MissionItem, target_system: int, target_component: int):
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4, item.x, item.y,
        item.z, item.mission_type)


@dataclass(frozen=True)
class ProtocolConfig:
    """What a mission server serves and how patiently (times in the clock's seconds).

    ``idle_item_result``: the MISSION_ACK result for an item that belongs to no upload in
    progress (none running, another sender's, or after the end); None ignores it. The spec
    leaves it open ("may respond with an appropriate error"): ArduPilot answers
    MAV_MISSION_ERROR, PX4 only logs. Ignoring is safer for a ground station whose last
    item crossed our final ACK: it is not told its accepted upload failed.
    """

    mission_types: frozenset[int] = frozenset({MAV_MISSION_TYPE_MISSION})
    max_items: int = 1000  # more: MAV_MISSION_NO_SPACE
    item_timeout_s: float = 0.25  # re-request an item after this (spec: 250 ms)
    max_retries: int = 5  # re-requests of one item before cancelling (spec: 5)
    idle_item_result: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "mission_types", frozenset(self.mission_types))
        if not self.mission_types or not all(0 <= t < MAV_MISSION_TYPE_ALL
                                             for t in self.mission_types):
            raise ValueError(f"mission_types {sorted(self.mission_types)} must be a non-empty "
                             "set of MAV_MISSION_TYPE values 0 .. 254")
        if not 0.01 <= self.item_timeout_s <= 60.0:
            raise ValueError(f"item_timeout_s {self.item_timeout_s} out of range (0.01 .. 60 s)")
        if not 0 <= self.max_retries <= 100:
            raise ValueError(f"max_retries {self.max_retries} out of range (0 .. 100)")
        if not 1 <= self.max_items <= 65535:
            raise ValueError(f"max_items {self.max_items} out of range (1 .. 65535)")


@dataclass
class Upload:
    """One upload in progress: who sends it, where to reach them, what is in so far."""

    mission_type: int
    partner: Partner
    peer: Any
    count: int
    staged: list[MissionItem] = field(default_factory=list)
    retries: int = 0  # re-requests of the expected item so far
    deadline_s: float = 0.0  # clock time of the next re-request

    @property
    def expected(self) -> int:
        return len(self.staged)


class MissionProtocol:
    """See the module docstring."""

    def __init__(self, send: Send, clock: Callable[[], float],
                 config: ProtocolConfig | None = None, *,
                 validate: Validator | None = None, authorize: Authorize | None = None,
                 on_reject: OnReject | None = None,
                 on_accepted: Callable[[Any, Items], None] | None = None) -> None:
        self.send = send
        self.clock = clock
        self.config = config or ProtocolConfig()
        self.validate = validate
        self.authorize = authorize
        self.on_reject = on_reject
        self.on_accepted = on_accepted
        self._missions: dict[int, Items] = {t: () for t in self.config.mission_types}
        self._uploads: dict[int, Upload] = {}
        self._downloads: dict[tuple[Partner, int], Items] = {}
        self.last_result: int | None = None  # MAV_MISSION_RESULT of the last upload
        self.last_reason = ""

    # -- state -----------------------------------------------------------------------------

    def mission(self, mission_type: int = MAV_MISSION_TYPE_MISSION) -> Items:
        """The accepted items of ``mission_type``."""
        return self._missions[mission_type]

    def set_mission(self, items: Sequence[MissionItem],
                    mission_type: int = MAV_MISSION_TYPE_MISSION) -> None:
        """Replace a mission locally (e.g. one loaded from a file at start)."""
        if mission_type not in self._missions:
            raise ValueError(f"{type_name(mission_type)} is not served "
                             f"(mission_types {sorted(self._missions)})")
        self._missions[mission_type] = tuple(items)

    def upload(self, mission_type: int = MAV_MISSION_TYPE_MISSION) -> Upload | None:
        """The upload of ``mission_type`` in progress, or None."""
        return self._uploads.get(mission_type)

    @property
    def uploading(self) -> bool:
        return bool(self._uploads)

    @property
    def next_deadline_s(self) -> float | None:
        """The earliest clock time :meth:`poll` has something to do, or None."""
        return min((up.deadline_s for up in self._uploads.values()), default=None)

    def cancel_uploads(self) -> None:
        """Drop every upload in progress without a word (the server is closing)."""
        self._uploads.clear()

    def drop_peer(self, peer: Any) -> None:
        """Forget uploads that can only be answered through ``peer`` (its link is gone)."""
        for mission_type, up in list(self._uploads.items()):
            if up.peer is peer:
                del self._uploads[mission_type]

    # -- receive ---------------------------------------------------------------------------

    def handle(self, msg: Any, peer: Any = None) -> bool:
        """Serve a mission-protocol message (addressed to us: the caller checks);
        False for a message type this does not serve (see :data:`SERVED`)."""
        kind = msg.get_type()
        if kind not in SERVED:
            return False
        sender = msg.get_srcSystem(), msg.get_srcComponent()
        mission_type = getattr(msg, "mission_type", MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_ACK":
            self._on_ack(msg, sender, mission_type)
        elif mission_type not in self._missions and not (
                kind == "MISSION_CLEAR_ALL" and mission_type == MAV_MISSION_TYPE_ALL):
            self._ack(sender, peer, MissionResult.UNSUPPORTED, mission_type)
        elif kind == "MISSION_COUNT":
            self._on_count(msg, sender, peer, mission_type)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(msg, sender, peer, mission_type)
        elif kind == "MISSION_REQUEST_LIST":
            self._downloads[sender, mission_type] = self._missions[mission_type]
            self.send(mavlink.MAVLink_mission_count_message(
                sender[0], sender[1], len(self._missions[mission_type]), mission_type), peer)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = self._downloads.get((sender, mission_type), self._missions[mission_type])
            if not 0 <= msg.seq < len(items):
                self._ack(sender, peer, MissionResult.INVALID_SEQUENCE, mission_type)
            else:  # MISSION_REQUEST (deprecated) is answered with MISSION_ITEM_INT too
                self.send(item_to_message(items[msg.seq], *sender), peer)
        else:  # MISSION_CLEAR_ALL
            self._on_clear(msg, sender, peer, mission_type)
        return True

    def _on_count(self, msg: Any, sender: Partner, peer: Any, mission_type: int) -> None:
        what = type_name(mission_type)
        reason = self.authorize(msg, "upload") if self.authorize is not None else None
        running = self._uploads.get(mission_type)
        if reason is None and running is not None and running.partner != sender:
            reason = (f"{what} upload denied: an upload from system {running.partner[0]} "
                      "is in progress")
        if reason is not None:
            self._reject(sender, peer, MissionResult.DENIED, reason, mission_type)
            return
        self._uploads.pop(mission_type, None)  # the same sender starting again restarts
        if msg.count > self.config.max_items:
            self._reject(sender, peer, MissionResult.NO_SPACE,
                         f"{what} has {msg.count} items, at most {self.config.max_items} fit",
                         mission_type)
            return
        if msg.count == 0:  # the spec: an empty upload clears
            self._missions[mission_type] = ()
            self._record(MissionResult.ACCEPTED, "")
            self._ack(sender, peer, MissionResult.ACCEPTED, mission_type)
            return
        up = Upload(mission_type, sender, peer, msg.count)
        self._uploads[mission_type] = up
        log.info("%s upload of %d items from %d/%d", what, msg.count, *sender)
        self._request(up)

    def _on_item(self, msg: Any, sender: Partner, peer: Any, mission_type: int) -> None:
        up = self._uploads.get(mission_type)
        if up is None or up.partner != sender:
            if self.config.idle_item_result is not None:
                self._ack(sender, peer, self.config.idle_item_result, mission_type)
            return
        up.peer = peer
        if msg.seq < up.expected:
            return  # answer to a re-request that crossed the item: already have it
        if msg.seq > up.expected:
            log.info("%s item %d out of sequence (expected %d)", type_name(mission_type),
                     msg.seq, up.expected)
            up.retries += 1
            if up.retries > self.config.max_retries:
                self._fail(up, MissionResult.INVALID_SEQUENCE,
                           f"{type_name(mission_type)} upload: item {msg.seq} out of "
                           f"sequence, expected {up.expected}")
            else:
                self._request(up)
            return
        up.staged.append(item_from_message(msg))
        up.retries = 0
        if up.expected < up.count:
            self._request(up)
        else:
            self._complete(up)

    def _on_ack(self, msg: Any, sender: Partner, mission_type: int) -> None:
        up = self._uploads.get(mission_type)
        if up is not None and up.partner == sender:
            log.info("%s upload cancelled by %d/%d (%s)", type_name(mission_type), *sender,
                     MissionResult.name_of(msg.type))
            del self._uploads[mission_type]
        self._downloads.pop((sender, mission_type), None)  # the end of a download

    def _on_clear(self, msg: Any, sender: Partner, peer: Any, mission_type: int) -> None:
        reason = self.authorize(msg, "clear") if self.authorize is not None else None
        if reason is not None:
            self._reject(sender, peer, MissionResult.DENIED, reason, mission_type)
            return
        types = self._missions if mission_type == MAV_MISSION_TYPE_ALL else (mission_type,)
        for t in tuple(types):
            self._uploads.pop(t, None)
            self._missions[t] = ()
        self._ack(sender, peer, MissionResult.ACCEPTED, mission_type)

    # -- timers ----------------------------------------------------------------------------

    def poll(self) -> None:
        """Re-request or cancel every upload whose item is overdue at ``clock()``."""
        now = self.clock()
        for up in list(self._uploads.values()):
            if now < up.deadline_s or self._uploads.get(up.mission_type) is not up:
                continue
            up.retries += 1
            if up.retries > self.config.max_retries:
                self._fail(up, MissionResult.OPERATION_CANCELLED,
                           f"{type_name(up.mission_type)} upload timed out waiting for item "
                           f"{up.expected} of {up.count}")
                continue
            log.info("%s item %d: no answer, re-requesting (%d/%d)", type_name(up.mission_type),
                     up.expected, up.retries, self.config.max_retries)
            self._request(up)

    # -- upload steps ----------------------------------------------------------------------

    def _request(self, up: Upload) -> None:
        up.deadline_s = self.clock() + self.config.item_timeout_s
        self.send(mavlink.MAVLink_mission_request_int_message(
            up.partner[0], up.partner[1], up.expected, up.mission_type), up.peer)

    def _complete(self, up: Upload) -> None:
        del self._uploads[up.mission_type]
        items = tuple(up.staged)
        code, reason = MissionResult.ACCEPTED, ""
        if self.validate is not None:
            try:
                code, reason = self.validate(items)
            except Exception as exc:
                log.exception("mission validator failed")
                code, reason = MissionResult.ERROR, f"validation failed: {exc}"
        if code != MissionResult.ACCEPTED:
            self._reject(up.partner, up.peer, int(code), reason or MissionResult.name_of(code),
                         up.mission_type)
            self._record(int(code), reason)
            return
        self._missions[up.mission_type] = items  # the swap, after everything checked out
        self._record(MissionResult.ACCEPTED, "")
        self._ack(up.partner, up.peer, MissionResult.ACCEPTED, up.mission_type)
        log.info("%s of %d items accepted", type_name(up.mission_type), len(items))
        if self.on_accepted is not None:
            self.on_accepted(up.peer, items)

    def _fail(self, up: Upload, code: int, reason: str) -> None:
        del self._uploads[up.mission_type]
        self._reject(up.partner, up.peer, code, reason, up.mission_type)
        self._record(code, reason)

    def _record(self, code: int, reason: str) -> None:
        self.last_result = int(code)
        self.last_reason = reason

    # -- send ------------------------------------------------------------------------------

    def _ack(self, to: Partner, peer: Any, code: int, mission_type: int) -> None:
        self.send(mavlink.MAVLink_mission_ack_message(to[0], to[1], int(code), mission_type),
                  peer)

    def _reject(self, to: Partner, peer: Any, code: int, reason: str, mission_type: int) -> None:
        if self.on_reject is not None:
            self.on_reject(peer, int(code), reason)
        self._ack(to, peer, code, mission_type)
