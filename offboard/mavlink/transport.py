"""asyncio transports carrying raw MAVLink bytes, one small interface for all of them.

    link = await open_link("udpin://0.0.0.0:14540")
    item = await link.recv(timeout_s=1.0)       # Received(msg, peer)
    link.send(msg)                              # to every peer (or send(msg, peer))
    link.counters                               # bytes, messages, parse errors, bad CRC
    link.close()

A *peer* is one remote end: a UDP source address (``udpin`` learns them from what
arrives; ``udpout`` starts with its target), a TCP connection (``tcpin`` serves several),
or the serial device. Each peer has its own parser and packer (:class:`FrameCodec`),
so a partial frame from one cannot corrupt another's and each link has its own sequence
numbers, as PX4 keeps per link. Messages go either to ``on_message(msg, peer)`` (called
in the event loop, no queue) or, without it, to a bounded queue read by :meth:`Link.recv`.
Malformed input never raises out of the transport: it is counted.

``link.accept_only(peer)`` closes the link to everyone else: once the companion has
identified its autopilot, data from any other source (a flood, a spoofed telemetry
stream) is dropped before it is decoded and counted in ``counters.rejected_rx``, so it
costs one address comparison per datagram and cannot starve the real telemetry. Given the
autopilot's ``identity`` (system, component), the lock follows the autopilot, not its
address: once the accepted peer has been silent for ``RELOCK_SILENCE_S``, a datagram from
another address is decoded, and if it holds that identity's HEARTBEAT (signed, when the
link signs) the link accepts only the new address from then on (``on_relock``): a
mavlink-router or MAVProxy restart sends from a new port. While the autopilot talks, any
other source still costs one comparison; what is decoded and refused is counted as
rejected, nothing of it is delivered. Without signing, a sender that knows the ids can
take the link once the autopilot falls silent, as it can on any unsigned MAVLink link.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import struct
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink.codec import FrameCodec, LinkCounters, SigningConfig
from offboard.mavlink.url import LinkUrl, LinkUrlError, Scheme, parse_url

Address = tuple[str, int]
MessageHandler = Callable[[Any, "Peer"], None]
PeerHandler = Callable[["Peer"], None]

DEFAULT_SYSTEM_ID = 255  # a ground station / companion until told otherwise
DEFAULT_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
MAX_WRITE_BUFFER_B = 1 << 20  # a stream peer that does not read loses messages, not memory
RELOCK_SILENCE_S = 0.05
"""The accepted peer silent this long (s; an autopilot streams at 100-250 Hz) before
another address may take its place (``Link.accept_only``)."""
MAX_UDP_PEERS = 32  # udpin: the least recently heard learnt peer is forgotten beyond this
CONNECT_TIMEOUT_S = 5.0
MAX_DATAGRAM_B = 65535
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # (Linux's value; Python names it)
STAMP_BUFFER_B = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 64
_TIMESPEC = struct.Struct("@qq")  # struct timespec on 64-bit Linux: seconds, nanoseconds
MAX_DRAIN_DATAGRAMS = 4096  # one drain: a 2 MiB receive buffer of telemetry, bounded
MAX_DRAIN_BYTES = 2 << 20  # one drain of a stream, bounded the same way
STREAM_READ_B = 65536
log = logging.getLogger(__name__)


class LinkClosedError(ConnectionError):
    """The link was closed (by us, or the TCP/serial peer went away)."""


class Received(NamedTuple):
    msg: Any  # a pymavlink MAVLink_message
    peer: Peer


class Peer:
    """One remote end of a link, with its own codec and counters."""

    def __init__(self, link: Link, address: Any, codec: FrameCodec, fixed: bool = False,
                 transport: asyncio.BaseTransport | None = None) -> None:
        self.link = link
        self.address = address
        self.codec = codec
        self.fixed = fixed  # udpout target: never forgotten
        self.transport = transport
        self.last_rx_monotonic_s: float | None = None
        self.connected = True

    @property
    def counters(self) -> LinkCounters:
        return self.codec.counters

    def send(self, msg) -> bool:
        """Encode and send ``msg`` to this peer; False when it could not be written."""
        if not self.link._write(self, self.codec.pack(msg)):
            return False
        self.codec.counters.msgs_tx += 1
        return True

    def send_bytes(self, data: bytes) -> bool:
        return self.link._write(self, data)

    def __repr__(self) -> str:
        return f"Peer({self.link.url}, {self.address})"


class Link:
    """Base of every transport; see the module docstring."""

    def __init__(self, url: str, *, system_id: int = DEFAULT_SYSTEM_ID,
                 component_id: int = DEFAULT_COMPONENT_ID,
                 signing: SigningConfig | None = None,
                 on_message: MessageHandler | None = None,
                 on_peer: PeerHandler | None = None,
                 on_peer_lost: PeerHandler | None = None,
                 queue_size: int = 4096) -> None:
        self.url = url
        self.system_id = system_id
        self.component_id = component_id
        self.signing = signing
        self.on_message = on_message
        self.on_peer = on_peer
        self.on_peer_lost = on_peer_lost
        self.local_address: Address | None = None
        self.peers: list[Peer] = []
        self._retired = LinkCounters()  # counters of peers that are gone
        self._rejected = LinkCounters()  # what came from sources that are not accepted
        self._only: Peer | None = None  # accept_only(): the one peer heard from
        self._identity: tuple[int, int] | None = None  # accept_only(): whose it is
        self._on_relock: Callable[[Peer, Peer], None] | None = None
        self._queue: asyncio.Queue[Received | None] = asyncio.Queue()
        self._queue_size = queue_size
        self._closed = False

    # -- public ------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counters(self) -> LinkCounters:
        total = LinkCounters()
        total.add(self._retired)
        total.add(self._rejected)
        for peer in self.peers:
            total.add(peer.counters)
        return total

    async def start(self) -> None:
        raise NotImplementedError

    async def recv(self, timeout_s: float | None = None) -> Received:
        """The next message; raises ``TimeoutError`` or :class:`LinkClosedError`."""
        if self._closed and self._queue.empty():
            raise LinkClosedError(f"{self.url}: closed")
        async with asyncio.timeout(timeout_s):
            item = await self._queue.get()
        if item is None:
            self._queue.put_nowait(None)  # wake any other reader too
            raise LinkClosedError(f"{self.url}: closed")
        return item

    def drain(self) -> int:
        """Deliver what is waiting in the operating system's buffers now, before a
        staleness judgement; returns how many reads brought data. Whatever came while this
        process was not scheduled, or while a callback held the event loop, is still in the
        kernel: asyncio reads it only at the loop's next poll, after the judgement that
        wants it. Here, for TCP and serial: each peer's descriptor is read as its
        transport's own reader would (non-blocking, in order, the same protocol); UDP
        overrides it (every datagram, with the kernel's arrival stamp)."""
        n = 0
        for peer in list(self.peers):
            t = peer.transport
            if t is None or not peer.connected or t.is_closing() or not _is_reading(t):
                continue  # no descriptor (inproc), gone, or paused on purpose
            read = _stream_reader(t)
            got = 0
            while read is not None and got < MAX_DRAIN_BYTES and peer.connected:
                try:
                    data = read()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # a reset: the transport's own reader reports it
                if not data:
                    break  # nothing more (or EOF: the transport's reader closes it)
                got += len(data)
                n += 1
                self._deliver(peer, data, datagram=False)
        return n

    def accept_only(self, peer: Peer, identity: tuple[int, int] | None = None,
                    on_relock: Callable[[Peer, Peer], None] | None = None) -> None:
        """From now on, drop (and count) everything that does not come from ``peer``;
        sending to other peers is unaffected. ``identity``: the (system, component) whose
        HEARTBEAT from another address moves the lock there after ``RELOCK_SILENCE_S`` of
        silence (``on_relock(old, new)`` is called then); None: the address is fixed."""
        self._only = peer
        self._identity = identity
        self._on_relock = on_relock

    def _may_relock(self, now_s: float) -> bool:
        only = self._only
        return (self._identity is not None and only is not None
                and now_s - (only.last_rx_monotonic_s or 0.0) >= RELOCK_SILENCE_S)

    def _holds_identity(self, msgs: list) -> bool:
        """A HEARTBEAT of the accepted identity among ``msgs``, signed if the link signs
        (one that lets unsigned HEARTBEATs in must not let them move the lock)."""
        return any(m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                   and (m.get_srcSystem(), m.get_srcComponent()) == self._identity
                   and (self.signing is None or m.get_signed())
                   for m in msgs)

    def _relock(self, peer: Peer) -> None:
        old, self._only = self._only, peer
        if self._on_relock is not None and old is not None:
            self._call(self._on_relock, old, peer)

    @property
    def accepted_peer(self) -> Peer | None:
        return self._only

    def send(self, msg, peer: Peer | None = None) -> int:
        """Send ``msg`` to ``peer``, or to every peer; returns how many took it."""
        targets = (peer,) if peer is not None else tuple(self.peers)
        return sum(1 for p in targets if p.send(msg))

    def send_bytes(self, data: bytes, peer: Peer | None = None) -> int:
        targets = (peer,) if peer is not None else tuple(self.peers)
        return sum(1 for p in targets if p.send_bytes(data))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for peer in list(self.peers):
            if peer.transport is not None and peer.transport is not self._main_transport():
                peer.transport.close()
        self._close_transport()
        self._queue.put_nowait(None)

    # -- for the transports -------------------------------------------------------------

    def _new_peer(self, address: Any, fixed: bool = False,
                  transport: asyncio.BaseTransport | None = None) -> Peer:
        codec = FrameCodec(self.system_id, self.component_id, self.signing)
        peer = Peer(self, address, codec, fixed, transport)
        self.peers.append(peer)
        if self.on_peer is not None:
            self._call(self.on_peer, peer)
        return peer

    def _drop_peer(self, peer: Peer) -> None:
        if peer not in self.peers:
            return
        peer.connected = False
        self.peers.remove(peer)
        self._retired.add(peer.counters)
        if self.on_peer_lost is not None:
            self._call(self.on_peer_lost, peer)

    def _deliver(self, peer: Peer, data: bytes, datagram: bool,
                 arrival_s: float | None = None) -> None:
        """``arrival_s``: when the kernel received it (local monotonic clock), if known;
        else now, before decoding."""
        now_s = time.monotonic() if arrival_s is None else arrival_s
        if self._only is not None and peer is not self._only:
            if not self._may_relock(now_s):
                self._reject(len(data))
                return
            msgs = peer.codec.feed(data, datagram)  # (a stream: its parser state matters)
            if not self._holds_identity(msgs):
                self._rejected.rejected_rx += 1  # its bytes are in the peer's counters
                return
            self._relock(peer)
        else:
            msgs = peer.codec.feed(data, datagram)
        self._hand_on(peer, msgs, now_s)

    def _hand_on(self, peer: Peer, msgs: list, arrival_s: float) -> None:
        peer.last_rx_monotonic_s = arrival_s
        for msg in msgs:
            if self.on_message is not None:
                if not self._call(self.on_message, msg, peer):
                    peer.counters.handler_errors += 1
            else:
                if self._queue.qsize() >= self._queue_size:
                    self._queue.get_nowait()  # drop the oldest: fresh data matters more
                    peer.counters.dropped_rx += 1
                self._queue.put_nowait(Received(msg, peer))

    def _reject(self, n_bytes: int) -> None:
        self._rejected.rejected_rx += 1
        self._rejected.bytes_rx += n_bytes

    def _call(self, callback: Callable[..., None], *args: Any) -> bool:
        """Run a user callback; an exception in it must not close a TCP/serial stream
        (asyncio treats one from data_received as fatal) nor escape the transport."""
        try:
            callback(*args)
        except Exception:
            log.exception("%s: callback %r failed", self.url, callback)
            return False
        return True

    def _write(self, peer: Peer, data: bytes) -> bool:
        raise NotImplementedError

    def _write_stream(self, peer: Peer, data: bytes) -> bool:
        t = peer.transport
        if t is None or not peer.connected or t.is_closing():
            return False
        if t.get_write_buffer_size() > MAX_WRITE_BUFFER_B:
            peer.counters.dropped_tx += 1
            return False
        t.write(data)
        peer.counters.bytes_tx += len(data)
        return True

    def _main_transport(self) -> asyncio.BaseTransport | None:
        return None

    def _stream_lost(self, proto: _StreamProtocol) -> None:
        pass

    def _close_transport(self) -> None:
        pass


def _is_reading(transport: asyncio.BaseTransport) -> bool:
    try:
        return transport.is_reading()
    except (AttributeError, NotImplementedError):  # pyserial-asyncio does not say
        return True


def _stream_reader(transport: asyncio.BaseTransport) -> Callable[[], bytes] | None:
    """A non-blocking read of what ``transport`` has waiting (None: not readable here)."""
    sock = transport.get_extra_info("socket")
    if sock is not None:
        fd = sock.fileno()
        return lambda: os.read(fd, STREAM_READ_B)
    port = transport.get_extra_info("serial")  # pyserial-asyncio: its timeout is 0
    if port is not None:
        return lambda: port.read(STREAM_READ_B)
    return None


class _StreamProtocol(asyncio.Protocol):
    """One TCP connection or serial port: a peer whose bytes form one stream."""

    def __init__(self, link: Link, address: Any = None) -> None:
        self.link = link
        self.address = address
        self.peer: Peer | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        address = self.address
        if address is None:
            name = transport.get_extra_info("peername")
            address = tuple(name[:2]) if name else None
        self.peer = self.link._new_peer(address, transport=transport)

    def data_received(self, data: bytes) -> None:
        if self.peer is not None:
            self.link._deliver(self.peer, data, datagram=False)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.peer is not None:
            self.link._drop_peer(self.peer)
        self.link._stream_lost(self)


class UdpLink(Link):
    """One UDP socket bound to ``local``; sends to ``remotes`` (fixed peers) and to every
    address that has sent to it (learnt peers), so ``udpin`` answers whoever talks to it
    and ``udpout`` is a socket with one fixed peer. Parser reset per datagram.

    The socket is read by :meth:`drain`, which takes every datagram the kernel holds at
    once (asyncio's datagram transport takes one per event-loop pass): after a pause of
    the process (a loaded computer, a garbage collection) the backlog is delivered before
    any timer of that pass runs, so a watchdog never judges telemetry by what is still
    unread in the socket."""

    def __init__(self, url: str, local: Address, remotes: Sequence[Address] = (),
                 max_peers: int = MAX_UDP_PEERS, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        self._local = local
        self._remotes = tuple(remotes)
        self._max_peers = max_peers
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._by_address: dict[Address, Peer] = {}

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        remotes = [await _resolve(loop, self.url, a) for a in self._remotes]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind(self._local)
        except OSError as error:
            sock.close()
            raise OSError(error.errno, f"{self.url}: cannot bind {self._local[0]}:"
                          f"{self._local[1]}: {error.strerror}") from None
        with contextlib.suppress(OSError):  # bursts of 250 Hz telemetry: a deep buffer
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self._stamped = False
        with contextlib.suppress(OSError, AttributeError):  # the kernel's arrival stamps
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._stamped = True
        self._sock, self._loop = sock, loop
        loop.add_reader(sock.fileno(), self.drain)
        self.local_address = tuple(sock.getsockname()[:2])
        for address in remotes:
            if address not in self._by_address:
                self._by_address[address] = self._new_peer(address, fixed=True)

    def drain(self) -> int:
        """Deliver every datagram waiting in the socket now; returns how many. Each is
        stamped with the kernel's arrival time (SO_TIMESTAMPNS, on the system clock, moved
        to the monotonic one), so one that waited in the socket while this process was
        not scheduled is known to have waited (the loop's lateness, the e2e latency)."""
        sock = self._sock
        n = 0
        stamped = self._stamped
        if stamped:
            to_monotonic_s = time.monotonic() - time.time()
        for _ in range(MAX_DRAIN_DATAGRAMS):
            if sock is None:
                break
            arrival_s = None
            try:
                if stamped:
                    data, ancillary, _flags, address = sock.recvmsg(MAX_DATAGRAM_B,
                                                                    STAMP_BUFFER_B)
                    for level, kind, cdata in ancillary:
                        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                            sec, nsec = _TIMESPEC.unpack_from(cdata)
                            arrival_s = sec + nsec * 1e-9 + to_monotonic_s
                else:
                    data, address = sock.recvfrom(MAX_DATAGRAM_B)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from a peer not (yet) listening
                continue
            n += 1
            self._datagram(data, (address[0], address[1]), arrival_s)
            sock = self._sock  # a callback may have closed the link
        return n

    def _datagram(self, data: bytes, address: Address, arrival_s: float | None = None) -> None:
        only = self._only
        if only is not None and address != only.address:  # before any peer is learnt
            now_s = time.monotonic() if arrival_s is None else arrival_s
            if not self._may_relock(now_s):
                self._reject(len(data))
                return
            # the autopilot silent: is this it, from a new address? Decoded aside (a
            # datagram is whole), nothing learnt or counted but the rejection unless it is
            codec = FrameCodec(self.system_id, self.component_id, self.signing)
            msgs = codec.feed(data, datagram=True)
            if not self._holds_identity(msgs):
                self._reject(len(data))
                return
            peer = self._learn(address)
            self._retired.add(peer.codec.counters)
            peer.codec = codec  # its signing state (the timestamps seen) goes on from here
            self._relock(peer)
            self._hand_on(peer, msgs, now_s)
            return
        self._deliver(self._learn(address), data, datagram=True, arrival_s=arrival_s)

    def _learn(self, address: Address) -> Peer:
        """The peer at ``address``, learnt now if new (the least recently heard learnt
        peer forgotten beyond ``max_peers``)."""
        peer = self._by_address.get(address)
        if peer is None:
            learnt = [p for p in self.peers if not p.fixed]
            if len(learnt) >= self._max_peers:
                oldest = min(learnt, key=lambda p: p.last_rx_monotonic_s or 0.0)
                self._by_address.pop(oldest.address, None)
                self._drop_peer(oldest)
            peer = self._by_address[address] = self._new_peer(address)
        return peer

    def _write(self, peer: Peer, data: bytes) -> bool:
        if self._sock is None or self._closed:
            return False
        try:
            self._sock.sendto(data, peer.address)
        except (BlockingIOError, InterruptedError):  # the kernel's send buffer is full
            peer.counters.dropped_tx += 1
            return False
        except OSError:  # unreachable (no route, ICMP error queued): not sent
            return False
        peer.counters.bytes_tx += len(data)
        return True

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(sock.fileno())
            sock.close()


class TcpClientLink(Link):
    """``tcp://HOST:PORT``: one connection; closed when the server goes away."""

    def __init__(self, url: str, remote: Address, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        self._remote = remote
        self._transport: asyncio.BaseTransport | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                self._transport, _ = await loop.create_connection(
                    lambda: _StreamProtocol(self), *self._remote)
        except (OSError, TimeoutError) as error:
            raise ConnectionError(f"{self.url}: cannot connect: {error}") from None
        self.local_address = tuple(self._transport.get_extra_info("sockname")[:2])

    def _write(self, peer: Peer, data: bytes) -> bool:
        return self._write_stream(peer, data)

    def _stream_lost(self, proto: _StreamProtocol) -> None:
        if not self._closed:
            self._closed = True
            self._queue.put_nowait(None)

    def _close_transport(self) -> None:
        if self._transport is not None:
            self._transport.close()


class TcpServerLink(Link):
    """``tcpin://HOST:PORT``: a TCP server; every client connection is a peer."""

    def __init__(self, url: str, local: Address, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        self._local = local
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._server = await loop.create_server(
                lambda: _StreamProtocol(self), *self._local, family=socket.AF_INET,
                reuse_address=True)
        except OSError as error:
            raise OSError(error.errno, f"{self.url}: cannot listen on {self._local[0]}:"
                          f"{self._local[1]}: {error.strerror}") from None
        self.local_address = tuple(self._server.sockets[0].getsockname()[:2])

    def _write(self, peer: Peer, data: bytes) -> bool:
        return self._write_stream(peer, data)

    def _stream_lost(self, proto: _StreamProtocol) -> None:
        pass  # one client gone; the server goes on

    def _close_transport(self) -> None:
        if self._server is not None:
            self._server.close()


class SerialLink(Link):
    """``serial:///dev/ttyX:BAUD`` through pyserial-asyncio."""

    def __init__(self, url: str, device: str, baud: int, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        self._device = device
        self._baud = baud
        self._transport: asyncio.BaseTransport | None = None

    async def start(self) -> None:
        import serial  # pyserial, with pyserial-asyncio
        import serial_asyncio

        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await serial_asyncio.create_serial_connection(
                loop, lambda: _StreamProtocol(self, self._device), self._device,
                baudrate=self._baud)
        except (OSError, serial.SerialException) as error:
            raise ConnectionError(f"{self.url}: cannot open {self._device}: {error}") from None

    def _write(self, peer: Peer, data: bytes) -> bool:
        return self._write_stream(peer, data)

    def _stream_lost(self, proto: _StreamProtocol) -> None:
        if not self._closed:
            self._closed = True
            self._queue.put_nowait(None)

    def _close_transport(self) -> None:
        if self._transport is not None:
            self._transport.close()


class InprocLink(Link):
    """Two links in one process, paired by name: ``inprocin://NAME`` listens (one peer per
    link that connects), ``inproc://NAME`` connects (its one peer, fixed). A write is
    handed to the other end on the event loop (``call_soon``: in order, never within the
    writer's call), as a datagram; no socket, so it runs on any event loop, a virtual-time
    one included. Connecting to a name nobody listens on is refused, as a TCP port is."""

    _listening: dict[str, InprocLink] = {}

    def __init__(self, url: str, name: str, listen: bool, **kwargs: Any) -> None:
        super().__init__(url, **kwargs)
        self.name = name
        self.listen = listen
        self._other: dict[Peer, tuple[InprocLink, Peer]] = {}

    async def start(self) -> None:
        cls = type(self)
        if self.listen:
            if self.name in cls._listening:
                raise OSError(f"{self.url}: name in use")
            cls._listening[self.name] = self
            return
        server = cls._listening.get(self.name)
        if server is None:
            raise ConnectionRefusedError(f"{self.url}: nobody listens on {self.name!r}")
        mine = self._new_peer(("inproc", self.name), fixed=True)
        theirs = server._new_peer(("inproc", f"{self.name}#{id(self):x}"))
        self._other[mine] = (server, theirs)
        server._other[theirs] = (self, mine)

    def _write(self, peer: Peer, data: bytes) -> bool:
        pair = self._other.get(peer)
        if pair is None or not peer.connected:
            return False
        link, their_peer = pair
        peer.counters.bytes_tx += len(data)
        asyncio.get_running_loop().call_soon(link._arrive, their_peer, data)
        return True

    def _arrive(self, peer: Peer, data: bytes) -> None:
        if not self._closed and peer.connected:
            self._deliver(peer, data, True)

    def _close_transport(self) -> None:
        if self.listen and type(self)._listening.get(self.name) is self:
            del type(self)._listening[self.name]
        for mine, (link, theirs) in list(self._other.items()):
            link._other.pop(theirs, None)
            link._drop_peer(theirs)
            self._drop_peer(mine)
            if self.listen:
                link.close()  # the connected end sees the close, as a TCP client does
        self._other.clear()


async def _resolve(loop: asyncio.AbstractEventLoop, url: str, address: Address) -> Address:
    """A numeric IPv4 address, so that replies match the peer they came from."""
    try:
        infos = await loop.getaddrinfo(address[0], address[1], family=socket.AF_INET,
                                       type=socket.SOCK_DGRAM)
    except OSError as error:
        raise LinkUrlError(f"{url!r}: cannot resolve {address[0]!r}: {error}") from None
    return infos[0][4][0], infos[0][4][1]


def make_link(url: str | LinkUrl, **kwargs: Any) -> Link:
    """The :class:`Link` for ``url`` (not started); ``kwargs`` as :class:`Link` takes."""
    u = url if isinstance(url, LinkUrl) else parse_url(url)
    text = str(url)
    if u.scheme is Scheme.UDPIN:
        return UdpLink(text, u.address, (), **kwargs)
    if u.scheme is Scheme.UDPOUT:
        return UdpLink(text, ("0.0.0.0", 0), (u.address,), **kwargs)
    if u.scheme is Scheme.TCP:
        return TcpClientLink(text, u.address, **kwargs)
    if u.scheme is Scheme.TCPIN:
        return TcpServerLink(text, u.address, **kwargs)
    if u.scheme in (Scheme.INPROCIN, Scheme.INPROC):
        return InprocLink(text, u.host, u.scheme is Scheme.INPROCIN, **kwargs)
    return SerialLink(text, u.device, u.baud, **kwargs)


async def open_link(url: str | LinkUrl, **kwargs: Any) -> Link:
    """Parse ``url``, open the link (bind, listen, connect or open the port) and return it.

    Raises :class:`LinkUrlError` (a ``ValueError``) for a bad URL and ``OSError`` /
    ``ConnectionError`` naming the URL when the link cannot be opened.
    """
    link = make_link(url, **kwargs)
    await link.start()
    return link
