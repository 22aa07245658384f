"""The ground-station side of the mission protocol: upload, download, clear, start.

    result = await upload("udpout://10.0.0.2:14551", items, progress=print_progress)
    result.result            # MissionResult (MAV_MISSION_RESULT), ACCEPTED when it took it
    result.reason            # the STATUSTEXT the vehicle sent with a rejection

:class:`MissionClient` runs the client half of the protocol over an open
:class:`~offboard.mavlink.Link` (mavlink-devguide ``en/services/mission.md``): every message
that needs an answer is re-sent after ``timeout_s`` (spec default 1500 ms), at most
``retries`` (spec: 5) times, then the operation is given up; the server drives an upload
with MISSION_REQUEST_INT (legacy MISSION_REQUEST answered the same way) and ends it with
MISSION_ACK. Only messages from the target system and component, addressed to us, count.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.plan_import import MissionItem, load_mission_file
from offboard.mission.protocol import (
    MAV_MISSION_TYPE_MISSION,
    MissionResult,
    item_from_message,
    item_to_message,
)

GCS_SYSTEM_ID = 255
DEFAULT_TIMEOUT_S = 1.5  # spec: default timeout before re-sending
DEFAULT_RETRIES = 5  # spec: maximum re-sends
Progress = Callable[[int, int], None]
"""``progress(items_sent, total)``, called when a new item has been sent."""


class MissionError(RuntimeError):
    """A mission operation that failed; ``result`` is the MAV_MISSION_RESULT (or MAV_RESULT
    for a command), None when the vehicle never answered."""

    def __init__(self, what: str, result: int | None, detail: str = "") -> None:
        told = "no answer" if result is None else MissionResult.name_of(result)
        super().__init__(f"{what}: {told}{': ' + detail if detail else ''}")
        self.result = result


@dataclass(frozen=True)
class UploadResult:
    result: MissionResult
    items_sent: int  # distinct items the vehicle asked for and got
    total: int
    statustext: tuple[str, ...] = ()  # what the vehicle said meanwhile
    timed_out: bool = False  # no answer after the retries (result OPERATION_CANCELLED)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.result == MissionResult.ACCEPTED

    @property
    def reason(self) -> str:
        return "; ".join(self.statustext)


def format_result(r: UploadResult) -> str:
    what = "no answer from the vehicle" if r.timed_out else MissionResult.name_of(r.result)
    text = f"upload: {what} ({r.items_sent}/{r.total} items, {r.elapsed_s:.2f} s)"
    return text + (f": {r.reason}" if r.reason and not r.ok else "")


class _StatusText:
    """Reassembles STATUSTEXT chunks (MAVLink 2 ``id``/``chunk_seq``)."""

    def __init__(self) -> None:
        self.texts: list[str] = []
        self._parts: dict[int, list[bytes]] = {}

    def add(self, msg: Any) -> None:
        raw = msg.text
        data = raw.encode("utf-8", "replace") if isinstance(raw, str) else bytes(raw)
        data = data.split(b"\0", 1)[0]
        chunk_id = getattr(msg, "id", 0)
        if not chunk_id:
            self.texts.append(data.decode("utf-8", "replace"))
            return
        parts = self._parts.setdefault(chunk_id, [])
        parts.append(data)
        if len(data) < 50:
            self.texts.append(b"".join(self._parts.pop(chunk_id)).decode("utf-8", "replace"))


class MissionClient:
    """The client half of the mission protocol over ``link`` (opened without on_message:
    this reads the link's queue)."""

    def __init__(self, link: Any, target_system: int = 1,
                 target_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, *,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retries: int = DEFAULT_RETRIES) -> None:
        self.link = link
        self.target = (target_system, target_component)
        self.timeout_s = timeout_s
        self.retries = retries
        self.statustext = _StatusText()

    # -- plumbing ------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        self.link.send(msg)

    def _for_us(self, msg: Any) -> bool:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.target:
            return False
        if msg.get_type() == "STATUSTEXT":
            self.statustext.add(msg)
            return False
        ts, tc = getattr(msg, "target_system", None), getattr(msg, "target_component", None)
        return ts in (None, 0, self.link.system_id) and tc in (None, 0, self.link.component_id)

    async def _next(self, deadline: float) -> Any | None:
        """The next message from the target addressed to us, or None at ``deadline``."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                received = await self.link.recv(timeout_s=remaining)
            except TimeoutError:
                return None
            if self._for_us(received.msg):
                return received.msg

    async def wait_peer(self, timeout_s: float = 5.0) -> None:
        """A ``udpin``/``tcpin`` link has nobody to send to until the vehicle is heard."""
        deadline = time.monotonic() + timeout_s
        while not self.link.peers:
            if await self._next(deadline) is None and not self.link.peers:
                raise MissionError(f"{self.link.url}: nothing heard from system "
                                   f"{self.target[0]} component {self.target[1]}", None,
                                   "use udpout:// or tcp:// to reach the vehicle first")

    async def _exchange(self, request: Any, accept: Callable[[Any], Any | None],
                        what: str) -> Any:
        """Send ``request`` until ``accept(msg)`` returns something (re-sent on timeout)."""
        for _ in range(self.retries + 1):
            self._send(request)
            deadline = time.monotonic() + self.timeout_s
            while (msg := await self._next(deadline)) is not None:
                got = accept(msg)
                if got is not None:
                    return got
        raise MissionError(what, None, f"after {self.retries} retries")

    # -- operations ------------------------------------------------------------------------

    async def upload(self, items: Sequence[MissionItem],
                     progress: Progress | None = None) -> UploadResult:
        """Upload ``items`` (renumbered 0..n-1 in order); the vehicle's MAV_MISSION_RESULT."""
        await self.wait_peer()
        start = time.monotonic()
        items = [MissionItem(i, *_fields(it)[1:]) for i, it in enumerate(items)]
        n = len(items)
        first_text = len(self.statustext.texts)
        sent: set[int] = set()
        last = mavlink.MAVLink_mission_count_message(*self.target, n, MAV_MISSION_TYPE_MISSION)
        self._send(last)
        misses = 0
        deadline = time.monotonic() + self.timeout_s

        def result(code: int, timed_out: bool = False) -> UploadResult:
            return UploadResult(MissionResult(code), len(sent), n,
                                tuple(self.statustext.texts[first_text:]), timed_out,
                                time.monotonic() - start)

        while True:
            msg = await self._next(deadline)
            if msg is None:
                misses += 1
                if misses > self.retries:
                    return result(MissionResult.OPERATION_CANCELLED, timed_out=True)
                self._send(last)  # the COUNT or the last item got lost
                deadline = time.monotonic() + self.timeout_s
                continue
            kind = msg.get_type()
            if getattr(msg, "mission_type", MAV_MISSION_TYPE_MISSION) != MAV_MISSION_TYPE_MISSION:
                continue
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                if not 0 <= msg.seq < n:
                    continue
                last = item_to_message(items[msg.seq], *self.target)
                self._send(last)
                misses = 0
                deadline = time.monotonic() + self.timeout_s
                if msg.seq not in sent:
                    sent.add(msg.seq)
                    if progress is not None:
                        progress(len(sent), n)
            elif kind == "MISSION_ACK":
                return result(msg.type)

    async def download(self) -> tuple[MissionItem, ...]:
        """The vehicle's mission; raises :class:`MissionError`."""
        await self.wait_peer()

        def count(msg: Any) -> int | None:
            if msg.get_type() == "MISSION_COUNT":
                return int(msg.count)
            self._raise_on_ack(msg, "mission download")
            return None

        n = await self._exchange(mavlink.MAVLink_mission_request_list_message(
            *self.target, MAV_MISSION_TYPE_MISSION), count, "mission download: MISSION_COUNT")
        items: list[MissionItem] = []
        for seq in range(n):
            def item(msg: Any, seq: int = seq) -> MissionItem | None:
                if msg.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.seq == seq:
                    return item_from_message(msg)
                self._raise_on_ack(msg, "mission download")
                return None

            items.append(await self._exchange(mavlink.MAVLink_mission_request_int_message(
                *self.target, seq, MAV_MISSION_TYPE_MISSION), item,
                f"mission download: item {seq}"))
        self._send(mavlink.MAVLink_mission_ack_message(*self.target, MissionResult.ACCEPTED,
                                                       MAV_MISSION_TYPE_MISSION))
        return tuple(items)

    async def clear(self) -> MissionResult:
        await self.wait_peer()

        def ack(msg: Any) -> MissionResult | None:
            return MissionResult(msg.type) if msg.get_type() == "MISSION_ACK" else None

        return await self._exchange(mavlink.MAVLink_mission_clear_all_message(
            *self.target, MAV_MISSION_TYPE_MISSION), ack, "mission clear")

    async def start_mission(self, first: int = 0, last: int = 0) -> int:
        """MAV_CMD_MISSION_START; the COMMAND_ACK's MAV_RESULT."""
        await self.wait_peer()

        def ack(msg: Any) -> int | None:
            if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_MISSION_START:
                return int(msg.result)
            return None

        command = mavlink.MAVLink_command_long_message(
            *self.target, mavlink.MAV_CMD_MISSION_START, 0, first, last, 0, 0, 0, 0, 0)
        return await self._exchange(command, ack, "mission start")

    @staticmethod
    def _raise_on_ack(msg: Any, what: str) -> None:
        if msg.get_type() == "MISSION_ACK" and msg.type != MissionResult.ACCEPTED:
            raise MissionError(what, msg.type)


def _fields(item: MissionItem) -> tuple:
    return (item.seq, item.frame, item.command, item.current, item.autocontinue, item.param1,
            item.param2, item.param3, item.param4, item.x, item.y, item.z, item.mission_type)


async def upload(url: str, items: Sequence[MissionItem], target_system: int = 1,
                 target_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                 progress: Progress | None = None, *, system_id: int = GCS_SYSTEM_ID,
                 component_id: int = mavlink.MAV_COMP_ID_MISSIONPLANNER, signing: Any = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S,
                 retries: int = DEFAULT_RETRIES) -> UploadResult:
    """Open ``url`` as a ground station, upload ``items``, close; the upload's result.

    Raises ``OSError``/``ConnectionError``/``LinkUrlError`` when the link cannot be opened
    and :class:`MissionError` when nothing is heard on a ``udpin``/``tcpin`` link.
    """
    from offboard.mavlink import open_link

    link = await open_link(url, system_id=system_id, component_id=component_id,
                           signing=signing)
    try:
        client = MissionClient(link, target_system, target_component, timeout_s=timeout_s,
                               retries=retries)
        return await client.upload(items, progress)
    finally:
        link.close()


async def upload_file(url: str, path: str | Path, progress: Progress | None = None,
                      **kwargs: Any) -> UploadResult:
    """Read a ``.plan`` or ``.waypoints`` file and :func:`upload` its items (home first).

    Raises :class:`~offboard.mission.plan_import.PlanError` (a ``ConfigError``) for a bad file.
    """
    mission = load_mission_file(path)
    return await upload(url, mission.items, progress=progress, **kwargs)
