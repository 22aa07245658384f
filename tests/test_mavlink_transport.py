"""offboard.mavlink: URLs, the codec's robustness and signing, and every transport over
loopback (ephemeral ports, a pty pair for serial); every wait bounded."""

from __future__ import annotations

import asyncio
import os
import random
import tty

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink import (
    FrameCodec,
    LinkClosedError,
    LinkUrlError,
    Scheme,
    SigningConfig,
    SigningKeyError,
    load_signing_key,
    open_link,
    parse_url,
)

WAIT_S = 3.0
KEY = bytes(range(32))


def _hb():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                             mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def _cmd(command: int = 400):
    return mavlink.MAVLink_command_long_message(1, 1, command, 0, 1, 0, 0, 0, 0, 0, 0)


def run(coro, timeout_s: float = 10.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


# -- URLs ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("url", "scheme", "where"), [
    ("udpin://0.0.0.0:14540", Scheme.UDPIN, ("0.0.0.0", 14540)),
    ("udp://127.0.0.1:0", Scheme.UDPIN, ("127.0.0.1", 0)),  # MAVSDK's legacy spelling
    ("udpout://127.0.0.1:14550", Scheme.UDPOUT, ("127.0.0.1", 14550)),
    ("tcp://localhost:5760", Scheme.TCP, ("localhost", 5760)),
    ("tcpin://127.0.0.1:5760", Scheme.TCPIN, ("127.0.0.1", 5760)),
    ("serial:///dev/ttyAMA0:921600", Scheme.SERIAL, ("/dev/ttyAMA0", 921600)),
    ("serial:///dev/ttyUSB0", Scheme.SERIAL, ("/dev/ttyUSB0", 57600)),
    # the other tools' spellings, as they mean them
    ("udpin://:14540", Scheme.UDPIN, ("0.0.0.0", 14540)),  # MAVSDK: every address
    ("tcpout://192.168.1.5:5760", Scheme.TCP, ("192.168.1.5", 5760)),  # MAVSDK
    ("udpin:127.0.0.1:14540", Scheme.UDPIN, ("127.0.0.1", 14540)),  # pymavlink
    ("udp:0.0.0.0:14550", Scheme.UDPIN, ("0.0.0.0", 14550)),  # pymavlink/MAVProxy: listen
    ("udpout:10.0.0.1:14550", Scheme.UDPOUT, ("10.0.0.1", 14550)),
    ("tcp:127.0.0.1:5760", Scheme.TCP, ("127.0.0.1", 5760)),
    ("tcpin:0.0.0.0:5760", Scheme.TCPIN, ("0.0.0.0", 5760)),
    ("/dev/ttyAMA0,921600", Scheme.SERIAL, ("/dev/ttyAMA0", 921600)),  # MAVProxy
    ("/dev/ttyACM0", Scheme.SERIAL, ("/dev/ttyACM0", 57600)),  # pymavlink: a device path
    ("inprocin://plant-1", Scheme.INPROCIN, ("plant-1", 0)),
    ("inproc://plant-1", Scheme.INPROC, ("plant-1", 0)),
])
def test_parse_url_schemes(url, scheme, where):
    u = parse_url(url)
    assert u.scheme is scheme
    assert ((u.device, u.baud) if scheme is Scheme.SERIAL else u.address) == where


@pytest.mark.parametrize(("url", "why"), [
    ("127.0.0.1:14540", "SCHEME://"),
    ("udpx://127.0.0.1:1", "unknown scheme"),
    ("udpin://127.0.0.1", "HOST:PORT"),
    ("udpin://127.0.0.1:port", "not a number"),
    ("udpout://127.0.0.1:0", "out of range"),  # a target needs a real port
    ("tcp://127.0.0.1:70000", "out of range"),
    ("serial://:57600", "missing serial device"),
    ("serial:///dev/ttyS0:fast", "not a number"),
    ("udpout://:14550", "needs the HOST"),
    ("tcpx:127.0.0.1:1", "SCHEME://"),
    ("/dev/ttyAMA0,fast", "not a number"),
    ("", "expected a connection"),
    ("inproc://", "NAME"),
    ("inproc://a b", "NAME"),
])
def test_parse_url_errors_name_the_url(url, why):
    with pytest.raises(LinkUrlError) as info:
        parse_url(url)
    assert repr(url) in str(info.value) and why in str(info.value)


# -- codec ---------------------------------------------------------------------------------

def test_codec_counts_garbage_bad_crc_truncated_and_recovers():
    # GIVEN a datagram codec and frames from a sender
    tx, rx = FrameCodec(255, 190), FrameCodec(1, 1)
    good = tx.pack(_cmd())
    bad_crc = bytearray(tx.pack(_cmd()))
    bad_crc[-1] ^= 0xFF
    # WHEN a bad CRC, a truncated frame and garbage arrive as datagrams
    assert rx.feed(bytes(bad_crc), datagram=True) == []
    assert rx.feed(good[: len(good) // 2], datagram=True) == []
    assert rx.feed(b"\x00\x01garbage", datagram=True) == []
    # THEN each is counted, and the next good frame decodes
    c = rx.counters
    assert c.bad_crc == 1 and c.parse_errors >= 2 and c.msgs_rx == 0
    (msg,) = rx.feed(good, datagram=True)
    assert msg.get_type() == "COMMAND_LONG" and msg.command == 400
    assert c.msgs_rx == 1 and c.bytes_rx == len(bad_crc) + len(good) // 2 + 9 + len(good)


def test_codec_stream_keeps_partial_frame_between_reads():
    tx, rx = FrameCodec(255, 190), FrameCodec(1, 1)
    data = tx.pack(_hb()) + tx.pack(_cmd())
    msgs = []
    for i in range(0, len(data), 7):  # a stream delivers arbitrary chunks
        msgs += rx.feed(data[i:i + 7])
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "COMMAND_LONG"]
    assert rx.counters.errors == 0


def test_codec_pack_advances_sequence():
    tx, rx = FrameCodec(255, 190), FrameCodec(1, 1)
    seqs = [rx.feed(tx.pack(_hb()), True)[0].get_seq() for _ in range(3)]
    assert seqs == [0, 1, 2]


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.booleans())
def test_codec_never_raises_on_random_bytes(data, datagram):
    rx = FrameCodec(1, 1)
    rx.feed(data, datagram)
    # and good frames after the noise still decode: a datagram resets the parser; on a
    # stream a partial frame from the noise waits for at most 280 bytes, then the parser
    # rescans what it took and resynchronises, losing no good frame (8 x 45 bytes here)
    tx = FrameCodec(255, 190)
    got = []
    for _ in range(8):
        got += rx.feed(tx.pack(_cmd()), datagram)
    assert len([m for m in got if m.get_type() == "COMMAND_LONG"]) >= (8 if datagram else 7)


def test_signing_accepts_signed_rejects_bad_and_unsigned():
    # GIVEN a receiver with a key that refuses unsigned frames except HEARTBEAT
    signer = FrameCodec(255, 190, SigningConfig(KEY, link_id=3))
    wrong = FrameCodec(255, 191, SigningConfig(bytes(32)))
    plain = FrameCodec(255, 192)
    rx = FrameCodec(1, 1, SigningConfig(
        KEY, allow_unsigned=lambda msg_id: msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT))
    # WHEN a signed, a wrongly signed, an unsigned command and an unsigned heartbeat arrive
    frame = signer.pack(_cmd())
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
    assert [m.command for m in rx.feed(frame, True)] == [400]
    assert rx.feed(wrong.pack(_cmd()), True) == []
    assert rx.feed(plain.pack(_cmd()), True) == []
    assert [m.get_type() for m in rx.feed(plain.pack(_hb()), True)] == ["HEARTBEAT"]
    # THEN only the good signature and the allowed unsigned message pass
    assert rx.counters.bad_signature == 2 and rx.counters.msgs_rx == 2


def test_load_signing_key_raw_hex_and_errors(tmp_path):
    raw, hexed, bad = tmp_path / "raw.key", tmp_path / "hex.key", tmp_path / "bad.key"
    raw.write_bytes(KEY)
    hexed.write_text(KEY.hex() + "\n")
    bad.write_bytes(b"short")
    assert load_signing_key(raw) == KEY == load_signing_key(hexed)
    with pytest.raises(SigningKeyError, match="bad.key"):
        load_signing_key(bad)
    with pytest.raises(SigningKeyError, match="missing.key"):
        load_signing_key(tmp_path / "missing.key")


# -- transports over loopback -----------------------------------------------------------------

def test_udpin_learns_peers_and_udpout_sends_to_target():
    async def scenario():
        server = await open_link("udpin://127.0.0.1:0", system_id=1, component_id=1)
        host, port = server.local_address
        a = await open_link(f"udpout://{host}:{port}")
        b = await open_link(f"udpout://{host}:{port}", system_id=254)
        try:
            # WHEN two clients send; THEN the server sees two peers and answers each alone
            a.send(_hb())
            b.send(_cmd(31000))
            got = [await server.recv(WAIT_S), await server.recv(WAIT_S)]
            assert {r.msg.get_type() for r in got} == {"HEARTBEAT", "COMMAND_LONG"}
            assert len(server.peers) == 2
            from_b = next(r for r in got if r.msg.get_type() == "COMMAND_LONG")
            assert from_b.msg.get_srcSystem() == 254
            server.send(_cmd(42), from_b.peer)
            reply = await b.recv(WAIT_S)
            assert reply.msg.command == 42 and reply.msg.get_srcSystem() == 1
            with pytest.raises(TimeoutError):
                await a.recv(0.2)
            # broadcast reaches both; garbage is counted, not raised
            assert server.send(_hb()) == 2
            assert (await a.recv(WAIT_S)).msg.get_type() == "HEARTBEAT"
            a.send_bytes(os.urandom(50))
            a.send(_hb())
            await server.recv(WAIT_S)
            c = server.counters
            assert c.msgs_rx == 3 and c.errors >= 1 and c.msgs_tx == 3
            assert a.counters.msgs_tx == 2 and a.counters.bytes_tx > 50
        finally:
            for link in (server, a, b):
                link.close()
        with pytest.raises(LinkClosedError):
            await server.recv(WAIT_S)

    run(scenario())


def test_tcpin_serves_several_clients_and_tcp_client_sees_close():
    async def scenario():
        lost = asyncio.Event()
        server = await open_link("tcpin://127.0.0.1:0", system_id=1, component_id=1,
                                 on_peer_lost=lambda peer: lost.set())
        host, port = server.local_address
        c1 = await open_link(f"tcp://{host}:{port}")
        c2 = await open_link(f"tcp://{host}:{port}", system_id=200)
        try:
            c1.send(_hb())
            c2.send(_cmd(7))
            got = [await server.recv(WAIT_S), await server.recv(WAIT_S)]
            assert len(server.peers) == 2
            # a frame split across writes and garbage on one stream
            frame = c2.peers[0].codec.pack(_cmd(8))
            c2.send_bytes(b"\xff\x00junk" + frame[:5])
            await asyncio.sleep(0.05)
            c2.send_bytes(frame[5:])
            r = await server.recv(WAIT_S)
            assert r.msg.command == 8 and server.counters.parse_errors >= 1
            # replies go to the right client
            peer2 = next(g.peer for g in got if g.msg.get_type() == "COMMAND_LONG")
            server.send(_cmd(9), peer2)
            assert (await c2.recv(WAIT_S)).msg.command == 9
            with pytest.raises(TimeoutError):
                await c1.recv(0.2)
            # a client leaves: the server loses that peer only
            c1.close()
            await asyncio.wait_for(lost.wait(), WAIT_S)
            assert len(server.peers) == 1
            # the server closes: the client link closes
            server.close()
            with pytest.raises(LinkClosedError):
                while True:
                    await c2.recv(WAIT_S)
        finally:
            for link in (server, c1, c2):
                link.close()

    run(scenario())


def test_inproc_pairs_two_links_in_one_process_like_a_tcp_connection():
    async def scenario():
        # nobody listens yet: refused, naming the URL
        with pytest.raises(ConnectionError, match="inproc://pair"):
            await open_link("inproc://pair")
        server = await open_link("inprocin://pair", system_id=1, component_id=1)
        client = await open_link("inproc://pair", system_id=200)
        try:
            client.send(_cmd(7))
            got = await server.recv(WAIT_S)
            assert got.msg.command == 7 and got.msg.get_srcSystem() == 200
            server.send(_cmd(9), got.peer)
            assert (await client.recv(WAIT_S)).msg.command == 9
            assert client.counters.msgs_rx == 1 and server.counters.msgs_rx == 1
            # the listener closes: the client's link closes, and the name is free again
            server.close()
            with pytest.raises(LinkClosedError):
                await client.recv(WAIT_S)
            again = await open_link("inprocin://pair")
            again.close()
        finally:
            server.close()
            client.close()

    run(scenario())


def test_tcp_connect_refused_names_url():
    async def scenario():
        probe = await open_link("tcpin://127.0.0.1:0")
        port = probe.local_address[1]
        probe.close()
        await asyncio.sleep(0.05)
        with pytest.raises(ConnectionError, match=f"tcp://127.0.0.1:{port}"):
            await open_link(f"tcp://127.0.0.1:{port}")

    run(scenario())


def test_udpin_bind_conflict_names_url():
    async def scenario():
        first = await open_link("udpin://127.0.0.1:0")
        url = f"udpin://127.0.0.1:{first.local_address[1]}"
        try:
            with pytest.raises(OSError, match=url):
                await open_link(url)
        finally:
            first.close()

    run(scenario())


@pytest.fixture
def pty_pair():
    """A raw pseudo-terminal: (the master's descriptor, the slave's device name)."""
    master, slave = os.openpty()
    tty.setraw(master)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def test_serial_over_pty_pair_with_callback(pty_pair):
    master, name = pty_pair

    async def scenario():
        got = []
        arrived = asyncio.Event()

        def on_message(msg, peer):
            got.append(msg)
            arrived.set()

        link = await open_link(f"serial://{name}:115200", system_id=1, component_id=1,
                               on_message=on_message)
        try:
            sender = FrameCodec(255, 190)
            noise = bytes(random.Random(1).getrandbits(8) for _ in range(40))
            os.write(master, noise.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
                     + sender.pack(_cmd(11)))
            await asyncio.wait_for(arrived.wait(), WAIT_S)
            assert got[0].command == 11 and link.counters.parse_errors >= 1
            assert link.send(_hb()) == 1
            loop = asyncio.get_running_loop()
            rx = FrameCodec(255, 190)
            msgs: list = []
            async with asyncio.timeout(WAIT_S):
                while not msgs:
                    msgs += rx.feed(await loop.run_in_executor(None, os.read, master, 512))
            assert msgs[0].get_type() == "HEARTBEAT" and msgs[0].get_srcSystem() == 1
        finally:
            link.close()

    run(scenario())


def test_signed_link_end_to_end_over_udp():
    async def scenario():
        cfg = SigningConfig(KEY)
        server = await open_link("udpin://127.0.0.1:0", signing=cfg)
        port = server.local_address[1]
        good = await open_link(f"udpout://127.0.0.1:{port}", signing=SigningConfig(KEY, 1))
        plain = await open_link(f"udpout://127.0.0.1:{port}")
        try:
            plain.send(_cmd(5))
            good.send(_cmd(6))
            r = await server.recv(WAIT_S)
            assert r.msg.command == 6
            assert server.counters.bad_signature == 1
        finally:
            for link in (server, good, plain):
                link.close()

    run(scenario())


def test_failing_callback_is_counted_and_keeps_tcp_stream_open():
    # asyncio closes a stream whose protocol raises in data_received: the transport
    # must contain a handler's exception
    async def scenario():
        got = []
        second = asyncio.Event()

        def on_message(msg, peer):
            got.append(msg)
            if len(got) == 1:
                raise RuntimeError("handler bug")
            second.set()

        server = await open_link("tcpin://127.0.0.1:0", on_message=on_message)
        client = await open_link(f"tcp://127.0.0.1:{server.local_address[1]}")
        try:
            client.send(_hb())
            await asyncio.sleep(0.1)
            client.send(_hb())
            await asyncio.wait_for(second.wait(), WAIT_S)
            assert len(got) == 2 and server.counters.handler_errors == 1
            assert len(server.peers) == 1 and not client.closed
        finally:
            client.close()
            server.close()

    run(scenario())


def _ap_hb():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                             mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def test_accept_only_follows_the_autopilot_to_a_new_address_after_it_falls_silent():
    # GIVEN a udpin link locked to the autopilot (system 1, component 1) at one address,
    #       with its identity, and three other senders on other ports
    async def scenario():
        link = await open_link("udpin://127.0.0.1:0")
        host, port = link.local_address
        old, new, spoof, other = [await open_link(f"udpout://{host}:{port}", system_id=sid,
                                                  component_id=1) for sid in (1, 1, 1, 7)]
        relocks = []
        try:
            old.send(_ap_hb())
            peer = (await link.recv(WAIT_S)).peer
            link.accept_only(peer, (1, 1), on_relock=lambda a, b: relocks.append((a, b)))
            # WHEN another address sends the autopilot's HEARTBEAT while it talks (< 50 ms)
            old.send(_cmd(1))
            new.send(_ap_hb())
            # THEN it is refused
            assert (await link.recv(WAIT_S)).msg.command == 1
            with pytest.raises(TimeoutError):
                await link.recv(0.1)
            # WHEN the autopilot has been silent 0.1 s and another system's HEARTBEAT, and
            #      the autopilot's telemetry without a HEARTBEAT, come from other addresses
            other.send(_ap_hb())
            spoof.send(_cmd(2))
            with pytest.raises(TimeoutError):
                await link.recv(0.1)
            assert relocks == []
            # WHEN its HEARTBEAT comes from a new address (a router restarted)
            new.send(_ap_hb())
            new.send(_cmd(3))
            # THEN the lock moves there, once, and its messages are delivered; the old
            #      address is refused from then on
            assert (await link.recv(WAIT_S)).msg.get_type() == "HEARTBEAT"
            assert (await link.recv(WAIT_S)).msg.command == 3
            assert len(relocks) == 1 and relocks[0][0] is peer
            assert link.accepted_peer is relocks[0][1]
            assert link.accepted_peer.address[1] == new.local_address[1]
            old.send(_cmd(4))
            new.send(_cmd(5))
            assert (await link.recv(WAIT_S)).msg.command == 5
            # the refused candidates were not learnt: sending reaches the two autopilot
            # addresses only
            assert link.send(_cmd(6)) == 2
        finally:
            for lk in (link, old, new, spoof, other):
                lk.close()

    run(scenario())


def test_a_signing_link_moves_its_lock_only_for_a_signed_heartbeat():
    # GIVEN a signing udpin link that lets unsigned HEARTBEATs in (as MAVLink allows),
    #       locked to the autopilot's address with its identity
    async def scenario():
        cfg = SigningConfig(KEY, allow_unsigned=lambda msg_id: msg_id == 0)
        link = await open_link("udpin://127.0.0.1:0", signing=cfg)
        host, port = link.local_address
        first = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1,
                                signing=SigningConfig(KEY))
        plain = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1)
        signed = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1,
                                 signing=SigningConfig(KEY, link_id=2))
        try:
            first.send(_ap_hb())
            peer = (await link.recv(WAIT_S)).peer
            link.accept_only(peer, (1, 1))
            await asyncio.sleep(0.1)
            # WHEN an unsigned HEARTBEAT of the autopilot's ids comes from another address
            plain.send(_ap_hb())
            # THEN the lock stays
            with pytest.raises(TimeoutError):
                await link.recv(0.1)
            assert link.accepted_peer is peer
            # WHEN a signed one does THEN it moves
            signed.send(_ap_hb())
            assert (await link.recv(WAIT_S)).msg.get_signed()
            assert link.accepted_peer is not peer
        finally:
            for lk in (link, first, plain, signed):
                lk.close()

    run(scenario())


def test_a_datagram_that_waited_in_the_socket_is_stamped_when_it_arrived():
    # GIVEN a udpin link and a sender
    import time

    async def scenario():
        link = await open_link("udpin://127.0.0.1:0")
        host, port = link.local_address
        sender = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1)
        try:
            # WHEN a datagram arrives while this process does not run for 0.15 s
            sent_s = time.monotonic()
            sender.send(_cmd(1))
            time.sleep(0.15)  # noqa: ASYNC251 - blocks the loop: the datagram waits
            received = await link.recv(WAIT_S)
            read_s = time.monotonic()
            # THEN its arrival is the kernel's (SO_TIMESTAMPNS), not the late read
            arrival = received.peer.last_rx_monotonic_s
            assert arrival - sent_s < 0.02 and read_s - arrival > 0.13, (
                arrival - sent_s, read_s - arrival)
        finally:
            link.close()
            sender.close()

    run(scenario())


@pytest.mark.parametrize("kind", ["tcp", "serial"])
def test_a_streams_drain_delivers_what_waited_in_the_kernel_while_the_loop_was_held(
        kind, pty_pair):
    # GIVEN a stream link (TCP client, serial over a pty) with a message callback
    import time

    master, name = pty_pair

    async def scenario():
        got = []
        first = asyncio.Event()

        def on_message(msg, peer):
            got.append(msg)
            first.set()

        server = None
        if kind == "tcp":
            accepted = asyncio.Event()
            server = await open_link("tcpin://127.0.0.1:0", system_id=1, component_id=1,
                                     on_peer=lambda peer: accepted.set())
            host, port = server.local_address
            link = await open_link(f"tcp://{host}:{port}", on_message=on_message)
            await asyncio.wait_for(accepted.wait(), WAIT_S)
            send = server.send
        else:
            link = await open_link(f"serial://{name}:115200", on_message=on_message)
            codec = FrameCodec(1, 1)

            def send(msg):
                os.write(master, codec.pack(msg))
        try:
            send(_cmd(1))
            await asyncio.wait_for(first.wait(), WAIT_S)
            # WHEN three messages arrive while this process holds its event loop
            for c in (2, 3, 4):
                send(_cmd(c))
            time.sleep(0.1)  # noqa: ASYNC251 - the loop is held: nothing is read
            assert [m.command for m in got] == [1]
            # THEN the drain delivers them now, in order, and says it read something
            assert link.drain() >= 1
            assert [m.command for m in got] == [1, 2, 3, 4]
            # and a drain with nothing waiting reads nothing
            assert link.drain() == 0
        finally:
            link.close()
            if server is not None:
                server.close()

    run(scenario())


def test_accept_only_drops_every_other_source_before_decoding_and_counts_it():
    # GIVEN a udpin link that has heard from two senders, then accepts only the first
    async def scenario():
        link = await open_link("udpin://127.0.0.1:0")
        host, port = link.local_address
        first = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1)
        other = await open_link(f"udpout://{host}:{port}", system_id=1, component_id=1)
        try:
            first.send(_cmd(1))
            peer = (await link.recv(WAIT_S)).peer
            other.send(_cmd(2))
            assert (await link.recv(WAIT_S)).msg.command == 2
            link.accept_only(peer)
            # WHEN the other sends 50 valid frames and 10 of garbage, the first one frame
            for _ in range(50):
                other.send(_cmd(3))
            for _ in range(10):
                other.send_bytes(b"\xfd\x09garbage")
            first.send(_cmd(4))
            # THEN only the first's frame is delivered; the rest is counted, not decoded
            assert (await link.recv(WAIT_S)).msg.command == 4
            with pytest.raises(TimeoutError):
                await link.recv(0.2)
            c = link.counters
            assert c.rejected_rx == 60 and c.parse_errors == 0 and c.msgs_rx == 3
            assert link.send(_cmd(5)) == 2  # sending to every peer is unaffected
        finally:
            for lk in (link, first, other):
                lk.close()

    run(scenario())
