"""MAVSDK-style connection URLs, parsed into a typed :class:`LinkUrl`.

``udpin://HOST:PORT`` listen (replies go to whoever sent), ``udpout://HOST:PORT`` send
to, ``tcp://HOST:PORT`` connect, ``tcpin://HOST:PORT`` serve several clients,
``serial:///dev/ttyX:BAUD`` a serial port. The other tools' spellings are taken as they
mean them: MAVSDK's ``udp://`` (legacy ``udpin``), ``udpin://:14540`` (any address),
``tcpout://`` (connect), ``serial:///dev/ttyX`` (57600); pymavlink's and MAVProxy's
``udpin:HOST:PORT``, ``udp:HOST:PORT`` (listen), ``udpout:``, ``tcp:`` (connect),
``tcpin:``, a device path ``/dev/ttyX`` and MAVProxy's ``/dev/ttyX,BAUD``.
``inprocin://NAME`` / ``inproc://NAME`` pair two links in one process (the bundled plant
and the companion run together: tests on virtual time), no socket. Every error names the
URL.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Scheme(StrEnum):
    UDPIN = "udpin"
    UDPOUT = "udpout"
    TCP = "tcp"
    TCPIN = "tcpin"
    SERIAL = "serial"
    INPROCIN = "inprocin"
    INPROC = "inproc"


_ALIASES = {"udp": Scheme.UDPIN, "tcpout": Scheme.TCP}  # MAVSDK's other spellings
_COLON_SCHEMES = {"udp": Scheme.UDPIN, "udpin": Scheme.UDPIN, "udpout": Scheme.UDPOUT,
                  "tcp": Scheme.TCP, "tcpin": Scheme.TCPIN}  # pymavlink's SCHEME:HOST:PORT
_ANY_HOST = "0.0.0.0"
DEFAULT_BAUD = 57600  # MAVSDK's and MAVProxy's default serial rate
_SERVERS = (Scheme.UDPIN, Scheme.TCPIN)  # port 0 (ephemeral) only makes sense here
_INPROC = (Scheme.INPROCIN, Scheme.INPROC)


class LinkUrlError(ValueError):
    """A connection URL that cannot be used; the message names the URL."""


@dataclass(frozen=True, slots=True)
class LinkUrl:
    scheme: Scheme
    host: str = ""  # IP or name for udp/tcp
    port: int = 0
    device: str = ""  # serial device path
    baud: int = 0

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    def __str__(self) -> str:
        if self.scheme in _INPROC:
            return f"{self.scheme.value}://{self.host}"
        if self.scheme is Scheme.SERIAL:
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme.value}://{self.host}:{self.port}"


_FORMS = ("udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, tcpin://HOST:PORT, "
          "serial:///dev/ttyX:BAUD (or pymavlink's udpin:HOST:PORT, MAVProxy's "
          "/dev/ttyX,BAUD)")


def _serial(url: str, device: str, baud_text: str | None) -> LinkUrl:
    if not device:
        raise LinkUrlError(f"{url!r}: missing serial device, e.g. serial:///dev/ttyUSB0:57600")
    if baud_text is None:
        baud_text = str(DEFAULT_BAUD)
    try:
        baud = int(baud_text)
    except ValueError:
        raise LinkUrlError(f"{url!r}: baud rate {baud_text!r} is not a number") from None
    if not 50 <= baud <= 20_000_000:
        raise LinkUrlError(f"{url!r}: baud rate {baud} out of range (50 .. 20000000)")
    return LinkUrl(Scheme.SERIAL, device=device, baud=baud)


def parse_url(url: str) -> LinkUrl:
    """Parse one connection URL (any of the module docstring's forms); raises
    :class:`LinkUrlError` naming ``url``."""
    if not isinstance(url, str) or not url.strip():
        raise LinkUrlError(f"{url!r}: expected a connection: {_FORMS}")
    url = url.strip()
    if "://" not in url:
        if url.startswith("/") or url.upper().startswith("COM"):  # a serial device
            device, sep, baud_text = url.partition(",")  # (MAVProxy's DEVICE,BAUD)
            return _serial(url, device, baud_text if sep else None)
        name, sep, rest = url.partition(":")
        if not sep or name.lower() not in _COLON_SCHEMES:
            raise LinkUrlError(f"{url!r}: expected SCHEME://..., schemes: "
                               + ", ".join(s.value for s in Scheme) + f"; forms: {_FORMS}")
        return _host_port(url, _COLON_SCHEMES[name.lower()], rest)
    name, rest = url.split("://", 1)
    name = name.lower()
    try:
        scheme = _ALIASES.get(name) or Scheme(name)
    except ValueError:
        raise LinkUrlError(f"{url!r}: unknown scheme {name!r}, expected one of "
                           + ", ".join(s.value for s in Scheme)) from None
    if scheme is Scheme.SERIAL:
        device, sep, baud_text = rest.rpartition(":")
        return _serial(url, device, baud_text) if sep else _serial(url, rest, None)
    if scheme in _INPROC:
        name = rest.rstrip("/")
        if not name or not all(c.isalnum() or c in "_.-" for c in name):
            raise LinkUrlError(f"{url!r}: expected {scheme.value}://NAME (letters, digits, "
                               "'_', '.', '-')")
        return LinkUrl(scheme, host=name)
    return _host_port(url, scheme, rest)


def _host_port(url: str, scheme: Scheme, rest: str) -> LinkUrl:
    host, sep, port_text = rest.rstrip("/").rpartition(":")
    if not sep:
        raise LinkUrlError(f"{url!r}: expected {scheme.value}://HOST:PORT")
    host = host.strip("[]")
    if not host:
        if scheme not in _SERVERS:  # (MAVSDK's udpin://:14540: every address)
            raise LinkUrlError(f"{url!r}: {scheme.value} needs the HOST to send to")
        host = _ANY_HOST
    try:
        port = int(port_text)
    except ValueError:
        raise LinkUrlError(f"{url!r}: port {port_text!r} is not a number") from None
    low = 0 if scheme in _SERVERS else 1
    if not low <= port <= 65535:
        raise LinkUrlError(f"{url!r}: port {port} out of range ({low} .. 65535)")
    return LinkUrl(scheme, host=host, port=port)
