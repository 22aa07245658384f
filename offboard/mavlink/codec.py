"""pymavlink's generated codec (``MAVLink`` object, ``parse_buffer``, ``pack``) with the
counters and the robustness a transport needs: whatever arrives, :meth:`FrameCodec.feed`
returns the good messages and counts the rest; it never raises.

Signing (MAVLink 2): the same fields ``mavutil``'s ``setup_signing`` sets on the
``MAVLink`` object's ``signing`` (secret key, link id, initial timestamp in 10 us units
since 2015-01-01 00:00 UTC, sign outgoing, accept-unsigned callback); incoming frames with
a bad signature, or unsigned ones the callback refuses, are dropped by the codec as
"Invalid signature" and counted in ``bad_signature``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink import events

events.register()  # EVENT (410), which pymavlink's dialects lack: PX4's arming reasons

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC (MAVLink 2 signing spec)
KEY_LEN = 32

AllowUnsigned = Callable[[int], bool]
"""Called with the message id of an unsigned (or wrongly signed) frame; True accepts it."""


class SigningKeyError(ValueError):
    """A key file that is not 32 bytes (raw) or 64 hex digits; the message names it."""


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte secret key: the raw bytes, or 64 hex digits as text."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as error:
        raise SigningKeyError(f"signing key {str(p)!r}: {error.strerror}") from None
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(f"signing key {str(p)!r}: expected {KEY_LEN} raw bytes or "
                          f"{2 * KEY_LEN} hex digits, got {len(data)} bytes")


@dataclass(frozen=True)
class SigningConfig:
    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    allow_unsigned: AllowUnsigned | None = None  # None: every unsigned frame is refused

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link_id {self.link_id} out of range (0 .. 255)")


def signing_timestamp_now() -> int:
    """The signing clock: 10 us units since 2015-01-01 (wall time, as the spec says)."""
    return int(max(0.0, time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass
class LinkCounters:
    """Traffic of one peer or one link (sum of its peers)."""

    bytes_rx: int = 0
    bytes_tx: int = 0
    msgs_rx: int = 0
    msgs_tx: int = 0
    parse_errors: int = 0  # garbage between frames, truncated frames, bad lengths
    bad_crc: int = 0
    bad_signature: int = 0
    unknown: int = 0  # well-framed, id not in the dialect (CRC cannot be checked)
    dropped_tx: int = 0  # not sent: the peer's send buffer was full
    dropped_rx: int = 0  # received but the receive queue was full
    handler_errors: int = 0  # the on_message callback raised (logged, not propagated)
    rejected_rx: int = 0  # datagrams / stream bytes from a source the link does not accept

    @property
    def errors(self) -> int:
        return self.parse_errors + self.bad_crc + self.bad_signature + self.unknown

    def add(self, other: LinkCounters) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass
class FrameCodec:
    """One peer's parser and packer (own sequence number and signing state)."""

    system_id: int
    component_id: int
    signing: SigningConfig | None = None
    counters: LinkCounters = field(default_factory=LinkCounters)

    def __post_init__(self) -> None:
        self.mav = mavlink.MAVLink(None, self.system_id, self.component_id)
        self.mav.robust_parsing = True
        if self.signing is not None:
            s = self.mav.signing
            s.secret_key = self.signing.key
            s.link_id = self.signing.link_id
            s.sign_outgoing = self.signing.sign_outgoing
            s.timestamp = signing_timestamp_now()
            allow = self.signing.allow_unsigned
            s.allow_unsigned_callback = (None if allow is None
                                         else lambda _mav, msg_id: bool(allow(msg_id)))

    # -- receive -------------------------------------------------------------------------

    def feed(self, data: bytes, datagram: bool = False) -> list:
        """Parse ``data``; return the decoded messages, count everything else.

        After a bad frame (CRC, length, signature, unknown id) parsing resumes at the byte after the
        bad frame's start marker, not after its claimed length: a stray 0xFD must not
        swallow the good frames behind it. ``datagram``: ``data`` is one UDP datagram,
        which carries whole frames, so a leftover is a truncated frame: it is counted
        and scanned again from its second byte, and nothing is kept for the next
        datagram (a stream keeps a partial frame for the next read).
        """
        c = self.counters
        c.bytes_rx += len(data)
        good: list = []
        pending = bytes(data)
        while True:
            self._parse(pending, good)
            if not (datagram and self.mav.buf_len()):
                return good
            c.parse_errors += 1  # truncated frame
            pending = bytes(self.mav.buf[self.mav.buf_index + 1:])
            self.reset()

    def _parse(self, data: bytes, good: list) -> None:
        c = self.counters
        mav = self.mav
        chunk = data
        while True:
            try:
                msg = mav.parse_char(chunk)
            except Exception:  # the codec raises on some malformed frames despite robust mode
                c.parse_errors += 1
                self.reset()
                return
            chunk = b""
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "BAD_DATA":
                reason = getattr(msg, "reason", "")
                if "prefix" in reason:
                    c.parse_errors += 1
                    continue
                if "CRC" in reason:
                    c.bad_crc += 1
                elif "signature" in reason:
                    c.bad_signature += 1
                else:
                    c.parse_errors += 1
                # rescan from the byte after the bad frame's marker
                chunk = bytes(msg.data[1:]) + bytes(mav.buf[mav.buf_index:])
                self.reset()
            elif kind.startswith("UNKNOWN"):
                # an id outside the dialect: no CRC to check, so it may be noise that
                # swallowed real frames; rescan it like a bad frame (a genuine one then
                # also counts its payload as garbage)
                c.unknown += 1
                chunk = bytes(msg.data[1:]) + bytes(mav.buf[mav.buf_index:])
                self.reset()
            else:
                c.msgs_rx += 1
                good.append(msg)

    def reset(self) -> None:
        """Forget a partial frame."""
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    # -- send ------------------------------------------------------------------------------

    def pack(self, msg) -> bytes:
        """Encode ``msg`` with this peer's sequence number (and signature)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256  # pack() uses seq but does not advance it
        return data
