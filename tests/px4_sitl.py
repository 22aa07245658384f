"""Real PX4 SITL with PX4's SIH physics (``../shared/px4-sitl/``) as a process on loopback,
for the tests marked ``px4_sitl`` (``make test-px4``).

The wrapper script comes from the ``PX4_SITL`` environment variable; the tests are
skipped, saying why, when it is unset, and fail when it is set but does not run. Each
instance gets its own working directory and instance number ``N``: PX4 is MAVLink system
``1 + N``, sends its offboard/API link to 127.0.0.1:14540+N (the companion listens
there, ``udpin://``) and binds its ground-station link at 18570+N.

PX4's UDP links lock onto the first client address (IP and port) they hear from, for the
life of the process (``mavlink_receiver.cpp``: ``set_client_source_initialized``), so the
ground station of these tests (:class:`Px4Gcs`) always uses one local port per instance,
14560+N, as QGroundControl always uses 14550.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from tests.instance_lock import claim_instance
from tests.plant_process import autopilot_priority

SITL_ENV = "PX4_SITL"
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_CRITICAL = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
# PX4 custom_mode (px4_custom_mode.h): main mode << 16 | sub mode << 24.
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_RTL = (4 << 16) | (5 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
SIM_SENSOR_LOST = "Preflight Fail: No valid data from"  # commander: a sensor silent


def sitl_script() -> Path:
    """The ``px4-sitl`` wrapper named by ``PX4_SITL``; skips without it."""
    value = os.environ.get(SITL_ENV)
    if not value:
        pytest.skip(f"{SITL_ENV} is not set: real PX4 SITL tests need it "
                    "(make test-px4 sets it to ../shared/px4-sitl/px4-sitl)")
    path = Path(value)
    if not path.is_file():
        pytest.fail(f"{SITL_ENV}={value} does not exist")
    return path


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ports_free(n: int) -> bool:
    """Instance ``n``'s ports (offboard 14540+N / 14580+N, GCS 18570+N and ours 14560+N,
    SIH display 19450+N, payload 14280+N, gimbal 13030+N) are free now."""
    ports = (14540 + n, 14580 + n, 18570 + n, 14560 + n, 19450 + n, 14280 + n, 13030 + n)
    return all(_udp_free(p) for p in ports)


class Px4Sitl:
    """One real PX4 SITL process (SIH quad X, airframe 10040), at PX4's defaults."""

    def __init__(self, workdir: Path, instance: int | None = None) -> None:
        self.script = sitl_script()
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        # one instance per process on this machine while this object lives
        self.instance, self._instance_lock = (
            claim_instance("px4-sitl", range(4, 10), _ports_free) if instance is None
            else (instance, None))
        self.system_id = 1 + self.instance
        self.log_path = workdir / "px4.log"
        self.proc: subprocess.Popen | None = None
        self.started_s = 0.0
        self.started_at = 0
        self.starts = 0

    @property
    def url(self) -> str:
        """Where the companion connects (PX4 sends its offboard link there)."""
        return f"udpin://127.0.0.1:{14540 + self.instance}"

    @property
    def gcs_port(self) -> int:
        return 18570 + self.instance

    def start(self) -> None:
        """A fresh PX4 (parameters at airframe defaults), in the background."""
        self.stop()
        self.starts += 1
        work = self.workdir / f"run{self.starts}"
        self.started_at = self.log_size()  # this run's output begins here
        self._log = open(self.log_path, "a")
        self.proc = subprocess.Popen(
            [str(self.script), "-i", str(self.instance), "-w", str(work)],
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, preexec_fn=autopilot_priority)
        self.started_s = time.monotonic()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)  # the script shuts PX4 down cleanly
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5.0)
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_size(self) -> int:
        """Where PX4's output ends now: a mark for :meth:`simulator_fault`."""
        return self.log_path.stat().st_size if self.log_path.exists() else 0

    def simulator_fault(self, since: int = 0) -> str | None:
        """PX4's own line saying that SIH's simulated sensors stopped, in its output after
        byte ``since``, or None. On a starved host (measured on this VM: 40 % of CPU time
        stolen by its host while the suite runs; PX4's clock then runs 5-10 % slower than
        real time) PX4 SITL's 20 Hz sensor simulators (baro, mag, GPS: scheduled work
        items) fell silent in flight while the IMU went on, and PX4 itself reported
        "Preflight Fail: No valid data from Baro 0" and failed safe: the simulator broke,
        not the flight under test."""
        if not self.log_path.exists():
            return None
        with open(self.log_path, "rb") as f:
            f.seek(since)
            text = f.read().decode(errors="replace")
        return next((line.strip() for line in text.splitlines()
                     if SIM_SENSOR_LOST in line), None)


class Px4Gcs:
    """A ground station on PX4's GCS link (system 255, component 190), as the pilot.

    Bound to 127.0.0.1:14560+N for the whole test session: PX4 answers only the first
    address it heard from. ``recv_match`` keeps only what PX4 (system 1+N) sent."""

    def __init__(self, sitl: Px4Sitl) -> None:
        self.sitl = sitl
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 14560 + sitl.instance))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self._pending: list = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.sitl.gcs_port))

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4))  # MAV_TYPE_GCS, INVALID

    def drain(self) -> None:
        """Forget everything received so far (so the next message is fresh): what is queued
        in the socket now, not what keeps streaming in."""
        self._pending.clear()
        self.sock.setblocking(False)  # with a timeout, recv waits for the next datagram
        try:
            while True:
                self.sock.recv(65536)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.05)

    def recv_match(self, kinds: tuple[str, ...] | str, timeout_s: float = 5.0):
        kinds = (kinds,) if isinstance(kinds, str) else kinds
        deadline = time.monotonic() + timeout_s
        last_hb = 0.0
        while time.monotonic() < deadline:
            while self._pending:
                m = self._pending.pop(0)
                if m.get_type() in kinds:
                    return m
            if time.monotonic() - last_hb > 1.0:
                self.heartbeat()
                last_hb = time.monotonic()
            self._pending.extend(m for m in self._receive()
                                 if m.get_srcSystem() == self.sitl.system_id)
        return None

    def _receive(self) -> list:
        """The messages of one datagram (none when none came within the socket's 50 ms)."""
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return []
        return [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def command(self, command: int, params: tuple[float, ...] = (), component: int = 1,
                attempts: int = 3, wait_s: float = 2.0) -> tuple[int, list[str]]:
        """COMMAND_LONG to (1+N)/``component`` as the command protocol sends it (retried
        with the confirmation counting up while no ACK comes): the COMMAND_ACK result and
        the STATUSTEXTs from that component meanwhile."""
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        texts: list[str] = []
        for confirmation in range(attempts):
            self.send(self.mav.command_long_encode(self.sitl.system_id, component, command,
                                                   confirmation, *p))
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                m = self.recv_match(("COMMAND_ACK", "STATUSTEXT"), 0.2)
                if m is None or m.get_srcComponent() != component:
                    continue
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                elif m.command == command:
                    return m.result, texts
        pytest.fail(f"no COMMAND_ACK for command {command} from {self.sitl.system_id}/"
                    f"{component} after {attempts} attempts")

    def set_mode(self, custom_mode: int, timeout_s: float = 5.0) -> None:
        """MAV_CMD_DO_SET_MODE (main, sub), accepted, and HEARTBEAT showing it."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        result, texts = self.command(MAV_CMD_DO_SET_MODE, (1.0, float(main), float(sub)))
        assert result == 0, f"DO_SET_MODE {main}/{sub}: MAV_RESULT {result} {texts}"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hb = self.heartbeat_msg(2.0)
            if hb is not None and hb.custom_mode == custom_mode:
                return
        pytest.fail(f"PX4 accepted mode {main}/{sub} but its HEARTBEAT does not show it")

    def heartbeat_msg(self, timeout_s: float = 3.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hb = self.recv_match("HEARTBEAT", deadline - time.monotonic())
            if hb is not None and hb.get_srcComponent() == 1:
                return hb
        return None

    def armed(self, timeout_s: float = 5.0) -> bool:
        hb = self.heartbeat_msg(timeout_s)
        assert hb is not None, (f"no HEARTBEAT from PX4 in {timeout_s:.0f} s: "
                                f"{self.link_report()}")
        return bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    def link_report(self, window_s: float = 2.0) -> str:
        """What this link hears in the next ``window_s``: PX4's process state and, per
        sender, the messages and HEARTBEATs (for a failure message: a silent PX4, a PX4
        talking to another address, or a stalled host tell apart)."""
        counts: dict[str, list[int]] = {}
        deadline = time.monotonic() + window_s
        while time.monotonic() < deadline:
            for m in self._receive():
                n = counts.setdefault(f"{m.get_srcSystem()}/{m.get_srcComponent()}", [0, 0])
                n[0] += 1
                n[1] += m.get_type() == "HEARTBEAT"
        heard = ", ".join(f"{k}: {n} messages, {hb} HEARTBEAT"
                          for k, (n, hb) in sorted(counts.items())) or "nothing"
        return (f"PX4 {'running' if self.sitl.alive() else 'exited'}; in the next "
                f"{window_s:.0f} s this link ({self.sock.getsockname()[1]}) heard {heard}")

    def fresh(self, kind: str, timeout_s: float = 5.0):
        """The next ``kind`` message after what was buffered."""
        self.drain()
        m = self.recv_match(kind, timeout_s)
        assert m is not None, f"no {kind} from PX4"
        return m

    def altitude_m(self) -> float:
        """Height above home (GLOBAL_POSITION_INT relative_alt), m."""
        return self.fresh("GLOBAL_POSITION_INT").relative_alt / 1000.0

    def wait_disarmed(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hb = self.heartbeat_msg(2.0)
            if hb is not None and not hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                return
        pytest.fail(f"PX4 still armed {timeout_s:.0f} s later")

    def land_and_wait(self, timeout_s: float = 60.0) -> None:
        self.set_mode(PX4_LAND)
        self.wait_disarmed(timeout_s)

    def param(self, name: str) -> float:
        for _ in range(3):
            self.drain()  # a PARAM_VALUE broadcast earlier is not the answer
            self.send(self.mav.param_request_read_encode(self.sitl.system_id, 1,
                                                         name.encode(), -1))
            v = self._param_value_msg(name, 2.0)
            if v is not None:
                return _param_value(v)
        pytest.fail(f"no PARAM_VALUE for {name}")

    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET until PX4 reports the value; PX4 sends INT32 parameters byte-wise in
        the float. A PARAM_VALUE with the old value may still arrive after the PARAM_SET
        (the answer to a read, or PX4's broadcast of an earlier change): waited past."""
        got = None
        for _ in range(3):
            self.drain()
            self.send(self.mav.param_request_read_encode(self.sitl.system_id, 1,
                                                         name.encode(), -1))
            cur = self._param_value_msg(name, 2.0)
            if cur is None:
                continue
            ptype = cur.param_type
            wire = (struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
                    if ptype == MAV_PARAM_TYPE_INT32 else float(value))
            self.send(self.mav.param_set_encode(self.sitl.system_id, 1, name.encode(), wire,
                                                ptype))
            deadline = time.monotonic() + 2.0
            while (v := self._param_value_msg(name, deadline - time.monotonic())) is not None:
                got = _param_value(v)
                if math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
                    return got
        pytest.fail(f"PX4 did not take {name} = {value:g} (PARAM_SET three times; "
                    f"last reported {got})")

    def _param_value_msg(self, name: str, timeout_s: float):
        """The next PARAM_VALUE of ``name`` within ``timeout_s``, or None."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            v = self.recv_match("PARAM_VALUE", left)
            if v is not None and v.param_id == name:
                return v
        return None


def _param_value(v) -> float:
    if v.param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", v.param_value))[0])
    return float(v.param_value)
