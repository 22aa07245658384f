"""MAVLink EVENT (410) decoded as PX4 sends it, and the table of PX4's messages."""

from __future__ import annotations

import struct

from offboard.companion.vehicle import VehicleSession
from offboard.mavlink.codec import FrameCodec
from offboard.mavlink.events import MAVLink_event_message, fnv1a_24, px4_event_text
from offboard.mavlink.px4_events import EVENTS

PX4 = 1 << 24  # PX4's events namespace (events::ID: component 1 in the top byte)


def _event(name: str, args: bytes, log_levels: int = 0x33) -> MAVLink_event_message:
    sub_id = next(k for k, v in EVENTS.items() if v[0] == name)
    return MAVLink_event_message(0, 0, PX4 | sub_id, 12345, 7, log_levels, list(args))


def test_every_table_id_is_the_fnv1a_hash_of_its_name():
    # PX4's events::ID(name) = 1 << 24 | (fnv1a_32(name) & 0xFFFFFF): the ids in PX4's own
    # metadata agree with that for every event (FNV-1a: offset 0x811C9DC5, prime 0x01000193)
    assert len(EVENTS) > 300
    assert all(fnv1a_24(name) == sub_id for sub_id, (name, _, _) in EVENTS.items())
    # a value worked by hand for the empty name: the offset basis's low 24 bits
    assert fnv1a_24("") == 0x1C9DC5


def test_event_frame_round_trips_through_the_codec_with_its_crc():
    # GIVEN PX4's parachute check failing, as commander reports it: arguments navigation
    #       modes (uint32 bitfield) and the health component index (uint8)
    ev = _event("check_parachute_missing", struct.pack("<IB", 0xFFFFFFFF, 17))
    sender = FrameCodec(1, 1)
    frame = sender.pack(ev)
    # WHEN another codec parses it THEN it is one EVENT, CRC accepted (MAVLink 2 trims the
    # zero bytes at the end of the payload; the parser pads them back)
    got = FrameCodec(255, 190).feed(frame, datagram=True)
    assert [m.get_type() for m in got] == ["EVENT"]
    m = got[0]
    assert (m.id, m.event_time_boot_ms, m.sequence, m.log_levels) == (ev.id, 12345, 7, 0x33)
    assert bytes(m.arguments[:5]) == struct.pack("<IB", 0xFFFFFFFF, 17)
    # AND it reads as PX4's own message, at its external log level (low nibble: 3 ERROR)
    assert px4_event_text(m) == (3, "Parachute system missing")


def test_event_arguments_fill_the_message():
    # "Wind speed is above limit ({3:.1m/s})": arguments modes, component, then a float
    ev = _event("check_wind_too_high", struct.pack("<IBf", 1, 2, 12.5), log_levels=0x44)
    assert px4_event_text(ev) == (4, "Wind speed is above limit (12.5)")


def test_unknown_and_summary_events():
    assert px4_event_text(MAVLink_event_message(0, 0, PX4 | 0xABCDEF, 0, 0, 0x66)) == (
        6, "PX4 event 0x01abcdef")
    assert px4_event_text(_event("commander_arming_check_summary", b"")) is None
    assert px4_event_text(MAVLink_event_message(0, 0, (2 << 24) | 5, 0, 0, 0x66)) is None


def test_session_keeps_px4_events_as_what_the_autopilot_said():
    # GIVEN the EVENT as it arrives from PX4's autopilot component (1/1)
    frame = FrameCodec(1, 1).pack(_event("check_parachute_missing", struct.pack("<IB", 1, 17)))
    (ev,) = FrameCodec(255, 190).feed(frame, datagram=True)
    session = VehicleSession(lambda _m: 0, clock=lambda: 10.0)
    session.handle(ev, rx_s=10.0)
    # THEN it is kept with the texts the autopilot said (shown while the companion waits)
    assert [(t.rx_s, t.severity, t.text) for t in session.status_texts] == [
        (10.0, 3, "Parachute system missing")]
