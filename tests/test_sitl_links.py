"""The plant on several links at once (UDP like PX4 SITL, a TCP server like ArduPilot
SITL's 5760), the services clients need to connect (TIMESYNC, SYSTEM_TIME, SET_MODE acks,
the mission protocol, target echoes), MAVProxy as a real ground station, and the bench's
JSON. Loopback only, ephemeral ports, every wait bounded."""

from __future__ import annotations

import asyncio
import json
import math
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.config.controller import load_controller_config
from offboard.mavlink import FrameCodec, SigningConfig
from sitl_plant import mavlink_link
from sitl_plant.autopilot import RESULT_ACCEPTED, RESULT_TEMPORARILY_REJECTED, Mode, make_autopilot
from sitl_plant.mavlink_link import (
    MISSION_RETRIES,
    MISSION_RETRY_S,
    LinkConfig,
    MavlinkServer,
    parse_endpoints,
)
from sitl_plant.physics import load_vehicle

VEHICLE = load_vehicle("x390")
CFG = load_controller_config()
WAIT_S = 5.0
_KEEP = frozenset({"COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "TIMESYNC", "MISSION_COUNT",
                   "MISSION_REQUEST_INT", "MISSION_ITEM_INT", "MISSION_ACK"})


class Plant:
    """The server (UDP socket + a TCP server) on its own event-loop thread."""

    def __init__(self, flavor: str = "px4", speed: float = 1.0,
                 signing: SigningConfig | None = None, lockstep_s: float | None = None) -> None:
        self.ap = make_autopilot(flavor, VEHICLE, CFG, seed=0)
        cfg = LinkConfig(("127.0.0.1", 0), (), urls=("tcpin://127.0.0.1:0",),
                         signing=signing)
        self.server = MavlinkServer(self.ap, cfg, speed, lockstep_s=lockstep_s)
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        assert self._ready.wait(WAIT_S)
        self.udp_address = self.server.transports[0].local_address
        self.tcp_address = self.server.transports[1].local_address

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = asyncio.Event()
        self._loop.run_until_complete(self.server.start())
        self._ready.set()
        self._loop.run_until_complete(self.server.run(self._stop))
        self.server.close()
        self._loop.run_until_complete(asyncio.sleep(0.05))  # let transports finish closing
        self._loop.close()

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(WAIT_S)


class Client:
    """A blocking ground-station client: pymavlink's codec over a real socket."""

    def __init__(self, sock: socket.socket, address, datagram: bool,
                 signing: SigningConfig | None = None) -> None:
        self.sock, self.address, self.datagram = sock, address, datagram
        self.codec = FrameCodec(255, 190, signing)
        self.sock.settimeout(0.2)
        self.backlog: list = []

    @classmethod
    def udp(cls, address, signing: SigningConfig | None = None) -> Client:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", 0))
        c = cls(s, address, True, signing)
        c.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))  # be learnt as a peer
        return c

    @classmethod
    def tcp(cls, address, signing: SigningConfig | None = None) -> Client:
        return cls(socket.create_connection(address, timeout=WAIT_S), address, False, signing)

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        data = self.codec.pack(msg)
        if self.datagram:
            self.sock.sendto(data, self.address)
        else:
            self.sock.sendall(data)

    def _read(self) -> list:
        try:
            data = self.sock.recv(65535)
        except TimeoutError:
            return []
        assert data or self.datagram, "the plant closed the connection"
        return self.codec.feed(data, self.datagram)

    def wait_for(self, kind: str, pred=lambda m: True, timeout_s: float = WAIT_S):
        for m in self.backlog:
            if m.get_type() == kind and pred(m):
                self.backlog.remove(m)
                return m
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self._read():
                if m.get_type() == kind and pred(m):
                    return m
                if m.get_type() in _KEEP:
                    self.backlog.append(m)
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def none_of(self, kind: str, for_s: float) -> bool:
        deadline = time.monotonic() + for_s
        while time.monotonic() < deadline:
            if any(m.get_type() == kind for m in self._read()):
                return False
        return True

    def command(self, command: int, *params: float) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
        return self.wait_for("COMMAND_ACK", lambda m: m.command == command).result


@pytest.fixture
def px4():
    plant = Plant("px4")
    client = Client.udp(plant.udp_address)
    yield plant, client
    client.close()
    plant.close()


# -- several links at once ------------------------------------------------------------------

# -- lockstep -------------------------------------------------------------------------------

def _setpoint():
    """A companion's SET_ATTITUDE_TARGET (level, no rates, no thrust)."""
    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0],
                                                       0.0, 0.0, 0.0, 0.0)


def test_lockstep_holds_simulated_time_15_ms_past_the_last_setpoint(monkeypatch):
    # GIVEN a plant in lockstep at 15 ms whose wait for a late setpoint is made 10 s long
    monkeypatch.setattr(mavlink_link, "LOCKSTEP_WAIT_S", 10.0)
    plant = Plant("px4", lockstep_s=0.015)
    client = Client.udp(plant.udp_address)
    try:
        # WHEN a companion sends one setpoint and then nothing for 0.5 s of wall time
        client.send(_setpoint())
        time.sleep(0.3)
        held_s = plant.ap.t_s
        time.sleep(0.2)
        # THEN simulated time stopped 15 ms (one 1 ms step either way) past that setpoint
        assert plant.ap.t_s == held_s
        assert held_s - plant.server._setpoint_sim_s == pytest.approx(0.015, abs=0.0011)
        # WHEN the next setpoint comes: the next 15 ms run, and time stops again
        client.send(_setpoint())
        time.sleep(0.3)
        assert plant.ap.t_s - held_s == pytest.approx(0.015, abs=0.0011)
        assert plant.server.stats.lockstep_timeouts == 0
    finally:
        client.close()
        plant.close()


def test_lockstep_runs_on_in_real_time_once_the_setpoints_stop():
    # GIVEN a plant in lockstep at 15 ms (its wait for a late setpoint: LOCKSTEP_WAIT_S)
    plant = Plant("px4", lockstep_s=0.015)
    client = Client.udp(plant.udp_address)
    try:
        # WHEN a companion sends one setpoint and stops (a flight ended, a companion died)
        client.send(_setpoint())
        time.sleep(1.0)
        # THEN the plant waited once, LOCKSTEP_WAIT_S of wall time, and ran on in real
        #      time (over half of the second since: the rest is the wait and scheduling)
        st = plant.server.stats
        assert (st.lockstep_waits, st.lockstep_timeouts) == (1, 1)
        assert st.lockstep_wait_s == pytest.approx(mavlink_link.LOCKSTEP_WAIT_S, abs=0.03)
        assert plant.ap.t_s - plant.server._setpoint_sim_s > 0.5
    finally:
        client.close()
        plant.close()


def test_lockstep_out_of_range_is_refused():
    with pytest.raises(ValueError, match="lockstep_s = 2"):
        MavlinkServer(make_autopilot("px4", VEHICLE, CFG, seed=0), lockstep_s=2.0)
    from sitl_plant.cli import main
    assert main(["--lockstep", "5"]) == 2


def test_tcp_client_arms_and_sets_param_while_udp_client_connected():
    # GIVEN the ArduPilot flavour with a TCP client (like SITL's 5760) and a UDP client
    plant = Plant("ardupilot")
    tcp, udp = Client.tcp(plant.tcp_address), Client.udp(plant.udp_address)
    try:
        for client in (tcp, udp):
            hb = client.wait_for("HEARTBEAT")
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert mavutil.mode_string_v10(hb) == "STABILIZE"
        assert len(plant.server.links) == 2
        # WHEN the TCP client sets a parameter: the reply goes to it alone
        tcp.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, 6))
        assert tcp.wait_for("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS") \
            .param_value == 8.0
        assert plant.ap.params["GUID_OPTIONS"] == 8
        # a stream requested on TCP runs on TCP only (ArduPilot streams nothing unasked)
        assert tcp.command(511, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20000) == RESULT_ACCEPTED
        tcp.wait_for("ATTITUDE")
        assert udp.none_of("ATTITUDE", 0.3) and udp.none_of("PARAM_VALUE", 0.1)
        # WHEN it arms over TCP (after the estimator is ready): both links see it
        deadline = time.monotonic() + WAIT_S
        while tcp.command(400, 1) != RESULT_ACCEPTED:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        for client in (tcp, udp):
            client.wait_for("HEARTBEAT",
                            lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert plant.ap.armed
        # and garbage on the TCP stream is counted; the stream resynchronises
        bad = plant.server.stats.bad_data
        tcp.sock.sendall(os.urandom(300).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00"))
        assert tcp.command(31000) == 3  # MAV_RESULT_UNSUPPORTED
        assert plant.server.stats.bad_data > bad
        # WHEN the TCP client leaves, its link goes, the UDP one stays
        tcp.close()
        deadline = time.monotonic() + WAIT_S
        while len(plant.server.links) != 1:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        udp.wait_for("HEARTBEAT")
    finally:
        udp.close()
        tcp.close()
        plant.close()


def test_parse_endpoints_tcp_only_and_mixed():
    cfg = parse_endpoints(["tcpin://127.0.0.1:5760"])
    assert cfg.bind is None and cfg.peers == () and cfg.urls == ("tcpin://127.0.0.1:5760",)
    cfg = parse_endpoints(["udpin://127.0.0.1:14580", "tcpin://127.0.0.1:5760"])
    assert cfg.bind == ("127.0.0.1", 14580) and cfg.peers == LinkConfig.peers
    assert parse_endpoints([]) == LinkConfig()
    with pytest.raises(ValueError, match="'tcpin://127.0.0.1'"):
        parse_endpoints(["tcpin://127.0.0.1"])


def test_signed_plant_refuses_unsigned_and_signs_replies():
    # GIVEN a plant with a signing key; one client with the key, one without
    key = bytes(range(100, 132))
    plant = Plant("px4", signing=SigningConfig(key))
    signed = Client.tcp(plant.tcp_address, SigningConfig(key, link_id=1))
    plain = Client.udp(plant.udp_address)
    try:
        # WHEN both ask for an unknown command
        plain.send(mavlink.MAVLink_command_long_message(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0))
        assert signed.command(31000) == 3
        # THEN only the signed one is answered, and the answer is signed
        assert plain.none_of("COMMAND_ACK", 0.5)
        assert plant.server.transports[0].counters.bad_signature >= 1
        assert signed.codec.counters.bad_signature == 0
        assert signed.codec.mav.signing.goodsig_count >= 1
    finally:
        plain.close()
        signed.close()
        plant.close()


# -- services ---------------------------------------------------------------------------------

def test_timesync_round_trip(px4):
    plant, client = px4
    # GIVEN a request (tc1 = 0, ts1 = our clock in ns)
    ts1 = time.monotonic_ns()
    t_before = plant.ap.t_s
    client.send(mavlink.MAVLink_timesync_message(0, ts1))
    reply = client.wait_for("TIMESYNC", lambda m: m.ts1 == ts1)
    rtt_ns = time.monotonic_ns() - ts1
    # THEN tc1 is the plant's (simulated) time in ns, ts1 echoed; a tc1 != 0 is no request
    assert t_before * 1e9 - 1e6 <= reply.tc1 <= plant.ap.t_s * 1e9 + 1e6
    assert 0 < rtt_ns < 1e9
    client.send(mavlink.MAVLink_timesync_message(5, 7))
    with pytest.raises(AssertionError):  # PX4's own requests (tc1 0) go on; no reply to it
        client.wait_for("TIMESYNC", lambda m: m.ts1 == 7, 0.3)


def test_system_time_streams_in_simulated_time(px4):
    plant, client = px4
    st = client.wait_for("SYSTEM_TIME", timeout_s=2.5)
    assert abs(st.time_boot_ms / 1000.0 - plant.ap.t_s) < 0.5
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 5.0


def test_set_mode_is_acked_as_do_set_mode(px4):
    plant, client = px4
    client.wait_for("HEARTBEAT")
    # PX4 AUTO.LOITER: custom_mode = 4 << 16 | 3 << 24
    client.send(mavlink.MAVLink_set_mode_message(1, 1, (4 << 16) | (3 << 24)))
    ack = client.wait_for("COMMAND_ACK", lambda m: m.command == 176)
    assert ack.result == RESULT_ACCEPTED and plant.ap.mode is Mode.HOLD
    client.send(mavlink.MAVLink_set_mode_message(1, 1, 6 << 16))  # OFFBOARD, no setpoints
    # disarmed every mode is taken (UserModeIntention::change); armed OFFBOARD needs a signal
    assert client.wait_for("COMMAND_ACK", lambda m: m.command == 176).result == RESULT_ACCEPTED
    plant.ap.set_mode(Mode.HOLD)
    client.wait_for("HEARTBEAT", lambda m: m.system_status == 3)  # STANDBY: it can arm
    assert plant.ap.arm().result == RESULT_ACCEPTED
    client.send(mavlink.MAVLink_set_mode_message(1, 1, 6 << 16))
    assert client.wait_for("COMMAND_ACK", lambda m: m.command == 176).result \
        == RESULT_TEMPORARILY_REJECTED


def test_mission_download_upload_clear(px4):
    plant, client = px4

    def download(mission_type: int) -> list:
        client.send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
        count = client.wait_for("MISSION_COUNT", lambda m: m.mission_type == mission_type)
        items = []
        for seq in range(count.count):
            client.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
            items.append(client.wait_for("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s))
        client.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
        return items

    # GIVEN a fresh vehicle: every mission type downloads as empty
    for mission_type in (0, 1, 2):
        assert download(mission_type) == []
    # WHEN a 2-item mission is uploaded (the plant requests each item)
    wps = [(16, 473977420, 85455940, 10.0), (21, 473978420, 85456940, 0.0)]
    client.send(mavlink.MAVLink_mission_count_message(1, 1, len(wps), 0))
    for seq, (cmd, lat, lon, alt) in enumerate(wps):
        req = client.wait_for("MISSION_REQUEST_INT")
        assert req.seq == seq and req.mission_type == 0
        client.send(mavlink.MAVLink_mission_item_int_message(
            1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, 0, 0, 0,
            math.nan, lat, lon, alt, 0))
    ack = client.wait_for("MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    # THEN it downloads as uploaded; the fence is still empty
    got = download(0)
    assert [(m.command, m.x, m.y, m.z) for m in got] == wps
    assert download(1) == []
    # WHEN cleared: acked, empty again
    client.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert client.wait_for("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
    assert download(0) == []
    # an item without an upload in progress is denied
    client.send(mavlink.MAVLink_mission_item_int_message(
        1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0, 0))
    assert client.wait_for("MISSION_ACK").type == mavlink.MAV_MISSION_DENIED


class _RecordingPeer:
    """A transport peer that keeps what is sent to it (no socket: the plant in lockstep)."""

    address = ("test", 0)

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, msg) -> bool:
        self.sent.append(msg)
        return True


def test_mission_upload_retries_run_on_simulated_time():
    # GIVEN the plant stepped by hand (no wall clock anywhere) and a ground station that
    # announces a 2-item mission and then says nothing
    ap = make_autopilot("px4", VEHICLE, CFG, seed=0)
    server = MavlinkServer(ap, LinkConfig(None, ()))
    peer = _RecordingPeer()
    server._on_peer(peer)
    gcs = mavlink.MAVLink(None, 255, 190)
    wire = mavlink.MAVLink(None, 1, 1)
    server._on_message(wire.decode(bytearray(
        mavlink.MAVLink_mission_count_message(1, 1, 2, 0).pack(gcs))), peer)

    def requests() -> list[int]:
        out = [m.seq for m in peer.sent if m.get_type() == "MISSION_REQUEST_INT"]
        peer.sent.clear()
        return out

    def run_for(seconds: float) -> None:  # as MavlinkServer.run does, without its clock
        for _ in range(round(seconds / 0.001)):
            ap.step()
            server.mission_protocol.poll()

    assert requests() == [0]
    # THEN item 0 is asked for again every MISSION_RETRY_S of simulated time, however
    # long the test takes in wall time, MISSION_RETRIES times, then the upload is cancelled
    run_for(MISSION_RETRY_S - 0.01)
    assert requests() == []
    for _ in range(MISSION_RETRIES):
        run_for(MISSION_RETRY_S)
        assert requests() == [0]
    run_for(MISSION_RETRY_S)
    acks = [m for m in peer.sent if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [mavlink.MAV_MISSION_OPERATION_CANCELLED]
    assert not server.mission_protocol.uploading


def test_target_echoes_at_requested_interval():
    # GIVEN a PX4 vehicle taking off (the built-in controller follows targets)
    plant = Plant("px4", speed=2.0)
    client = Client.udp(plant.udp_address)
    try:
        client.wait_for("HEARTBEAT", lambda m: plant.ap.t_s > 0.6)
        assert client.command(511, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 20000) == 0
        assert client.command(511, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
                              20000) == 0
        assert client.none_of("ATTITUDE_TARGET", 0.3)  # disarmed: nothing to echo
        assert client.command(400, 1) == RESULT_ACCEPTED
        assert client.command(22, 0, 0, 0, math.nan, 0, 0, 3.0) == RESULT_ACCEPTED
        # THEN both echoes stream (50 Hz requested: > 20 in 1 s of wall time at x2)
        n_att = n_pos = 0
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            for m in client._read():
                if m.get_type() == "ATTITUDE_TARGET":
                    n_att += 1
                    assert 0.0 < m.thrust <= 1.0
                elif m.get_type() == "POSITION_TARGET_LOCAL_NED":
                    n_pos += 1
                    assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
        assert n_att > 20 and n_pos > 20
    finally:
        client.close()
        plant.close()


# -- ArduPilot GUIDED over UDP: GUID_TIMEOUT ----------------------------------------------------

def test_udp_ardupilot_guided_timeout_levels_and_holds():
    plant = Plant("ardupilot", speed=2.0)
    client = Client.udp(plant.udp_address)
    try:
        client.wait_for("HEARTBEAT", lambda m: plant.ap.t_s > 0.6)
        client.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, 9))
        client.wait_for("PARAM_VALUE", lambda m: m.param_id == "GUID_TIMEOUT")
        assert client.command(176, 1, 4) == RESULT_ACCEPTED  # GUIDED
        assert client.command(400, 1) == RESULT_ACCEPTED
        assert client.command(511, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000) == 0
        # WHEN climb-rate 0.75 (1.25 m/s up) streams at 50 Hz for 2.5 s wall (5 s sim: the
        # 2 s arming delay, then 3 s of climb) with a roll rate, then stops
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            client.send(mavlink.MAVLink_set_attitude_target_message(
                0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.05, 0.0, 0.0, 0.75))
            time.sleep(0.01)
        t_stop = plant.ap.t_s
        z_stop = client.wait_for("LOCAL_POSITION_NED",  # fresh, not from the socket buffer
                                 lambda m: m.time_boot_ms >= 1000 * t_stop).z
        assert z_stop < -1.0 and plant.ap.airborne
        # THEN after GUID_TIMEOUT (1 s sim) it levels, zero climb rate, still GUIDED
        def mean_state(after_s: float) -> tuple[float, float]:
            # mean of 10 samples (0.2 s): the measured state is noisy, with outliers
            first = client.wait_for("LOCAL_POSITION_NED",
                                    lambda m: m.time_boot_ms > 1000 * (t_stop + after_s))
            samples = [first] + [client.wait_for("LOCAL_POSITION_NED") for _ in range(9)]
            return (sum(m.z for m in samples) / 10.0, sum(m.vz for m in samples) / 10.0)

        # it climbs on at 1.25 m/s until the time-out (1 s), then holds its height:
        # z_a - z_stop ~ -1.25 - braking; from 2.5 s to 3.5 s after the stop no drift
        z_a, _ = mean_state(2.5)
        z_b, vz_b = mean_state(3.5)
        assert -2.2 < z_a - z_stop < 0.0, (z_a, z_stop)
        assert abs(z_b - z_a) < 0.3 and abs(vz_b) < 0.3, (z_a, z_b, vz_b)
        q = plant.ap.plant.attitude_q
        assert math.hypot(q[1], q[2]) < 0.05
        hb = client.wait_for("HEARTBEAT")
        assert mavutil.mode_string_v10(hb) == "GUIDED" and plant.ap.armed
    finally:
        client.close()
        plant.close()


# -- MAVProxy as a real ground station ---------------------------------------------------------

def _mavproxy() -> str | None:
    exe = Path(sys.executable).parent / "mavproxy.py"
    return str(exe) if exe.exists() else shutil.which("mavproxy.py")


@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy is not installed (test extra)")
def test_mavproxy_changes_mode_over_tcp(tmp_path):
    # GIVEN the ArduPilot flavour with MAVProxy on its TCP server, commands on stdin
    # (its --cmd runs before the first HEARTBEAT is processed, so modes are unknown then)
    plant = Plant("ardupilot", speed=1.0)
    host, port = plant.tcp_address
    proc = subprocess.Popen(
        [sys.executable, _mavproxy(), f"--master=tcp:{host}:{port}", "--no-state"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=tmp_path)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()

    def expect(text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        seen = []
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                continue
            seen.append(line)
            if text in line:
                return
        raise AssertionError(f"MAVProxy never printed {text!r}; it printed {seen!r}")

    try:
        expect("Mode STABILIZE", 20.0)
        # WHEN the operator types "mode GUIDED", then "mode LOITER"
        proc.stdin.write("mode GUIDED\n")
        proc.stdin.flush()
        expect("DO_SET_MODE: ACCEPTED", WAIT_S)
        assert plant.ap.mode is Mode.OFFBOARD  # ArduPilot GUIDED
        expect("Mode GUIDED", WAIT_S)  # from the next HEARTBEAT
        proc.stdin.write("mode LOITER\n")
        proc.stdin.flush()
        expect("Mode LOITER", WAIT_S)
        assert plant.ap.mode is Mode.HOLD
    finally:
        proc.kill()
        proc.wait(WAIT_S)
        plant.close()


# -- CLI: several links, bench JSON ------------------------------------------------------------

def test_cli_serves_udp_and_tcp_and_bench_json_keys(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_plant.cli", "--flavor", "ardupilot", "--status-period",
         "0", "--mavlink", "udpin://127.0.0.1:0", "--mavlink", "tcpin://127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(15.0, proc.kill)
    watchdog.start()
    try:
        first = proc.stdout.readline()
        assert "listening on udp 127.0.0.1:" in first and "tcp server on 127.0.0.1:" in first
        port = int(first.split("tcp server on 127.0.0.1:")[1].split(",")[0])
        tcp = Client.tcp(("127.0.0.1", port))
        try:
            assert tcp.wait_for("HEARTBEAT").autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        finally:
            tcp.close()
        proc.terminate()
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT_S)
    assert proc.returncode == 0 and "Traceback" not in err
    # the bench: keys only, no timing assertions
    out_json = tmp_path / "bench.json"
    done = subprocess.run(
        [sys.executable, "-m", "sitl_plant.cli", "--bench", "--bench-seconds", "1",
         "--json", str(out_json)], capture_output=True, text=True, timeout=40)
    assert done.returncode == 0, done.stderr
    report = json.loads(out_json.read_text())
    assert {"telemetry_hz", "messages", "runs"} <= set(report)
    for run in report["runs"]:
        assert {"speed", "wall_s", "sim_s", "sim_per_real", "keeps_up", "overruns",
                "cpu_fraction_of_one_core", "received_hz"} <= set(run)
