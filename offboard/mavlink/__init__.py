"""MAVLink link layer: asyncio transports (UDP, TCP, serial) carrying pymavlink's
generated codec, MAVSDK-style URLs, counters and MAVLink 2 signing. No ``mavutil``."""

from offboard.mavlink.codec import (
    FrameCodec,
    LinkCounters,
    SigningConfig,
    SigningKeyError,
    load_signing_key,
)
from offboard.mavlink.transport import (
    Link,
    LinkClosedError,
    Peer,
    Received,
    SerialLink,
    TcpClientLink,
    TcpServerLink,
    UdpLink,
    make_link,
    open_link,
)
from offboard.mavlink.url import LinkUrl, LinkUrlError, Scheme, parse_url

__all__ = [
    "FrameCodec", "Link", "LinkClosedError", "LinkCounters", "LinkUrl", "LinkUrlError",
    "Peer", "Received", "Scheme", "SerialLink", "SigningConfig", "SigningKeyError",
    "TcpClientLink", "TcpServerLink", "UdpLink", "load_signing_key", "make_link",
    "open_link", "parse_url",
]
