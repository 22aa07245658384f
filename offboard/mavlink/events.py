"""MAVLink's events protocol (EVENT, id 410), as PX4 speaks it, decoded to text.

pymavlink's dialects (2.4.x) lack EVENT, so :func:`register` adds it to the dialect the
project's codec uses, from its definition in MAVLink's common.xml (fields in wire order:
``id`` uint32, ``event_time_boot_ms`` uint32, ``sequence`` uint16,
``destination_component``, ``destination_system``, ``log_levels`` uint8, ``arguments``
uint8[40]; CRC extra 160, computed from those fields as mavgen does).

PX4 sends its health and arming-check results as events on every link (the companion's
too), and its legacy STATUSTEXTs only where a ground station's HEARTBEAT was seen
(``streams/STATUSTEXT.hpp``): on the companion's link the events are PX4's only way of
saying why it will not arm. :func:`px4_event_text` renders one with PX4's own message
(``offboard.mavlink.px4_events``, generated from PX4's event metadata).
"""

from __future__ import annotations

import re
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink.px4_events import ENUM_TYPES, EVENTS

# EVENT is in MAVLink's common.xml but not in pymavlink 2.4.x's dialects: typed in here.
MAVLINK_MSG_ID_EVENT = 410
EVENT_CRC_EXTRA = 160
PX4_COMPONENT_NAMESPACE = 1  # PX4's events: id >> 24 == 1 (events::ID)
# PX4's protocol-level summaries (the results in bitfields), not messages for people.
_SUMMARIES = ("commander_arming_check_summary", "commander_health_summary")
_ARG = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I",
        "int32_t": "i", "uint64_t": "Q", "int64_t": "q", "float": "f"}
_PLACEHOLDER = re.compile(r"\{(\d+)(?::[^}]*)?\}")
_TAGS = re.compile(r"</?[a-z]+[^>]*>")


class MAVLink_event_message(mavlink.MAVLink_message):
    """EVENT (410): an event from a component (MAVLink events protocol)."""

    id = MAVLINK_MSG_ID_EVENT
    msgname = "EVENT"
    fieldnames = ["destination_component", "destination_system", "id", "event_time_boot_ms",
                  "sequence", "log_levels", "arguments"]
    ordered_fieldnames = ["id", "event_time_boot_ms", "sequence", "destination_component",
                          "destination_system", "log_levels", "arguments"]
    fieldtypes = ["uint8_t", "uint8_t", "uint32_t", "uint32_t", "uint16_t", "uint8_t",
                  "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {"event_time_boot_ms": "ms"}
    native_format = bytearray(b"<IIHBBBB")
    orders = [3, 4, 0, 1, 2, 5, 6]
    lengths = [1, 1, 1, 1, 1, 1, 40]
    array_lengths = [0, 0, 0, 0, 0, 0, 40]
    crc_extra = EVENT_CRC_EXTRA
    unpacker = struct.Struct("<IIHBBB40B")
    instance_field = None
    instance_offset = -1

    def __init__(self, destination_component: int, destination_system: int, id: int,
                 event_time_boot_ms: int, sequence: int, log_levels: int,
                 arguments=(0,) * 40) -> None:
        mavlink.MAVLink_message.__init__(self, MAVLINK_MSG_ID_EVENT, "EVENT")
        self._fieldnames = MAVLink_event_message.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.destination_component = destination_component
        self.destination_system = destination_system
        self.id = id
        self.event_time_boot_ms = event_time_boot_ms
        self.sequence = sequence
        self.log_levels = log_levels
        self.arguments = list(arguments) + [0] * (40 - len(arguments))

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.id, self.event_time_boot_ms, self.sequence, self.destination_component,
            self.destination_system, self.log_levels, *self.arguments),
            force_mavlink1=force_mavlink1)


def register() -> None:
    """Teach the dialect EVENT (idempotent)."""
    mavlink.mavlink_map[MAVLINK_MSG_ID_EVENT] = MAVLink_event_message


def fnv1a_24(name: str) -> int:
    """PX4's ``events::ID`` without its namespace: FNV-1a (32 bit) of ``name``, low 24 bits."""
    h = 0x811C9DC5
    for c in name.encode():
        h = ((h ^ c) * 0x01000193) & 0xFFFFFFFF
    return h & 0xFFFFFF


def _arguments(types: tuple[str, ...], raw: bytes) -> list:
    values, offset = [], 0
    for kind in types:
        code = _ARG.get(ENUM_TYPES.get(kind, kind))
        if code is None:
            break  # an argument type this table does not know: stop, keep what we have
        size = struct.calcsize(code)
        if offset + size > len(raw):
            break
        values.append(struct.unpack_from("<" + code, raw, offset)[0])
        offset += size
    return values


def px4_event_text(msg) -> tuple[int, str] | None:
    """``(MAV_SEVERITY, text)`` of a PX4 EVENT: its message with the arguments filled in;
    ``(severity, "PX4 event 0x...")`` for an id the table does not have; None for PX4's
    protocol-level summaries and events of other namespaces."""
    if msg.id >> 24 != PX4_COMPONENT_NAMESPACE:
        return None
    severity = msg.log_levels & 0x0F  # the external log level, MAV_SEVERITY's scale
    known = EVENTS.get(msg.id & 0xFFFFFF)
    if known is None:
        return severity, f"PX4 event {msg.id:#010x}"
    name, message, types = known
    if name in _SUMMARIES:
        return None
    args = _arguments(types, bytes(msg.arguments))

    def fill(m: re.Match) -> str:
        i = int(m.group(1)) - 1
        if i >= len(args):
            return m.group(0)
        v = args[i]
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    return severity, _TAGS.sub("", _PLACEHOLDER.sub(fill, message))
