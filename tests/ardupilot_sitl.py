"""Real ArduCopter SITL (``../shared/ardupilot-sitl/``) as a process on loopback, for the
tests marked ``ardupilot_sitl`` (``make test-ardupilot``).

The binary's wrapper script comes from the ``ARDUPILOT_SITL`` environment variable; the
tests are skipped, saying why, when it is unset, and fail when it is set but does not run.
Each instance gets its own working directory (eeprom, logs) and instance number, so its
ports are 5760 + 10 I (serial 0: the companion) and 5762 + 10 I (serial 1: a ground
station, used by the tests to act as the pilot).
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.instance_lock import claim_instance
from tests.plant_process import autopilot_priority

SITL_ENV = "ARDUPILOT_SITL"
TEST_PARAMS = {
    # What the user sets beforehand (issue 9: "only GUID_OPTIONS = 8 set by the user"):
    "GUID_OPTIONS": 8,
    # Test convenience, not flight behaviour: land at 0.9 m/s below 10 m (default 0.5 m/s),
    # so each landing takes about 11 s, and touches down below the 1 m/s of a "hard" hit.
    "LAND_SPEED": 90,
}


def sitl_binary() -> Path:
    """The ``arducopter-sitl`` wrapper named by ``ARDUPILOT_SITL``; skips without it."""
    value = os.environ.get(SITL_ENV)
    if not value:
        pytest.skip(f"{SITL_ENV} is not set: real ArduCopter SITL tests need it "
                    "(make test-ardupilot sets it to ../shared/ardupilot-sitl/arducopter-sitl)")
    path = Path(value)
    if not path.is_file():
        pytest.fail(f"{SITL_ENV}={value} does not exist")
    return path


def _ports_free(instance: int) -> bool:
    """Instance ``instance``'s serial-0 and serial-1 TCP ports are free now."""
    return all(_port_free(p) for p in (5760 + 10 * instance, 5762 + 10 * instance))


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class ArduPilotSitl:
    """One real ArduCopter SITL process (the "+" quad, ArduPilot's physics)."""

    def __init__(self, workdir: Path, params: dict[str, float] | None = None,
                 serial1: str | None = None) -> None:
        """``serial1``: SITL's serial 1 on this device (``uart:DEVICE:BAUD``, e.g. a pty
        of ``tests.serial_relay``) instead of its TCP port 5762 + 10 I."""
        self.binary = sitl_binary()
        self.serial1 = serial1
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        # one instance per process on this machine while this object lives
        self.instance, self._instance_lock = claim_instance("ardupilot-sitl", range(3, 60),
                                                            _ports_free)
        self.port = 5760 + 10 * self.instance
        self.gcs_port = self.port + 2
        self.param_file = workdir / "test.parm"
        self.param_file.write_text("".join(f"{k} {v}\n" for k, v in
                                           {**TEST_PARAMS, **(params or {})}.items()))
        self.log_path = workdir / "sitl.log"
        self.proc: subprocess.Popen | None = None
        self.started_s = 0.0

    @property
    def url(self) -> str:
        """Where the companion connects (MAVSDK-style URL)."""
        return f"tcp://127.0.0.1:{self.port}"

    def _command(self) -> list[str]:
        if self.serial1 is None:
            return [str(self.binary), "-I", str(self.instance), "--param-file",
                    str(self.param_file)]
        # the wrapper takes no --serialN: its own command line (arducopter-sitl's exec),
        # with serial 1 on the device
        here = self.binary.resolve().parent
        return ["env", f"LD_PRELOAD={here / 'loopback_only.so'}", str(here / "arducopter"),
                "--model", "+", "--speedup", "1", "-I", str(self.instance),
                "--home", "-35.363261,149.165230,584,353",
                "--defaults", f"{here / 'copter.parm'},{self.param_file.resolve()}",
                "--serial0", f"tcp:{self.port}", "--serial1", f"uart:{self.serial1}", "-w"]

    def start(self) -> None:
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            self._command(),
            cwd=self.workdir, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True, preexec_fn=autopilot_priority)
        self.started_s = time.monotonic()
        deadline = time.monotonic() + 20.0
        while _port_free(self.port):
            if self.proc.poll() is not None:
                pytest.fail(f"ArduPilot SITL exited at start (rc {self.proc.returncode}): "
                            f"{self.log_path.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"ArduPilot SITL not listening on {self.port} after 20 s")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if getattr(self, "_log", None) is not None:
            self._log.close()

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")


def tlog_messages(path: str | Path, kinds: tuple[str, ...]) -> list:
    """Messages of ``kinds`` in a ``.tlog`` (8-byte timestamp + raw packet records)."""
    data = Path(path).read_bytes()
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    out = []
    i = 0
    while i + 8 < len(data):
        # A record is the timestamp then one frame; parse the frame after the stamp.
        i += 8
        start = data[i]
        if start == 0xFD:
            length = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif start == 0xFE:
            length = 8 + data[i + 1]
        else:
            break
        msgs = mav.parse_buffer(data[i:i + length]) or []
        out += [m for m in msgs if m.get_type() in kinds]
        i += length
    return out


def ground_hits(tlog: str | Path, sitl_output: str) -> list[str]:
    """ArduPilot SITL's "SIM Hit ground at X m/s" reports, from the flight's STATUSTEXTs
    and the SITL console."""
    texts = [m.text for m in tlog_messages(tlog, ("STATUSTEXT",))]
    lines = [line for line in sitl_output.splitlines() if "Hit ground" in line]
    return [t for t in texts if "Hit ground" in t] + lines


def hit_speed_m_s(report: str) -> float:
    """The speed in a "Hit ground at 6.7 m/s" report."""
    return float(report.split("Hit ground at")[1].split("m/s")[0])
