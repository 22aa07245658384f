"""A serial line between two programs on one machine, as a UART cable is between a
flight controller and a Raspberry Pi: two pseudo-terminal pairs joined by a relay
process. Each program opens one slave device (:attr:`SerialRelay.a`, :attr:`.b`) as its
serial port; bytes written at one end come out of the other at most ``baud / 10`` bytes
per second (8N1), so a link asked for more than its baud rate carries falls behind as a
UART does (the sender's buffer fills), instead of a pty's unlimited rate.

    with SerialRelay(921600) as line:
        plant: --mavlink serial://{line.a}:921600     companion: serial://{line.b}:921600

``python tests/serial_relay.py BAUD`` is the relay itself: it prints the two device
names, then relays until stdin closes (its parent gone).
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import threading
import time
import tty

BITS_PER_BYTE = 10  # 8N1
CHUNK_B = 256  # at most this much moves per write: the throttle's granularity


def _pump(src: int, dst: int, rate_b_s: float, stop: threading.Event) -> None:
    """Copy ``src`` to ``dst`` at most ``rate_b_s`` bytes per second."""
    next_s = time.monotonic()
    pending = b""
    while not stop.is_set():
        if not pending:
            ready, _, _ = select.select([src], [], [], 0.1)
            if not ready:
                continue
            try:
                pending = os.read(src, 4096)
            except OSError:  # the other end closed its slave (EIO): wait for it to reopen
                time.sleep(0.01)
                continue
        chunk, pending = pending[:CHUNK_B], pending[CHUNK_B:]
        now = time.monotonic()
        if next_s > now:
            time.sleep(next_s - now)
        next_s = max(next_s, now) + len(chunk) / rate_b_s
        try:
            os.write(dst, chunk)
        except OSError:
            pending = b""  # nobody on the other end: the bytes are lost, as on a cable


def relay(baud: int, out=sys.stdout) -> None:
    """Open the two pty pairs, print their slave names, relay until stdin closes."""
    ends = []
    for _ in range(2):
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        ends.append((master, slave, os.ttyname(slave)))  # (the slave fd stays open: no EIO)
    (ma, _sa, a), (mb, _sb, b) = ends
    print(a, b, flush=True, file=out)
    stop = threading.Event()
    rate = baud / BITS_PER_BYTE
    threads = [threading.Thread(target=_pump, args=(ma, mb, rate, stop), daemon=True),
               threading.Thread(target=_pump, args=(mb, ma, rate, stop), daemon=True)]
    for t in threads:
        t.start()
    sys.stdin.read()  # until the parent closes our stdin (or dies)
    stop.set()


class SerialRelay:
    """The relay as a separate process (it stands for the cable: no share of the test
    process's interpreter), at the autopilot's priority."""

    def __init__(self, baud: int) -> None:
        from tests.plant_process import autopilot_priority

        self.baud = baud
        self.proc = subprocess.Popen(
            [sys.executable, __file__, str(baud)], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, text=True, preexec_fn=autopilot_priority)
        line = self.proc.stdout.readline().split()
        if len(line) != 2:
            self.close()
            raise RuntimeError(f"serial relay did not start: {line!r}")
        self.a, self.b = line

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> SerialRelay:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    relay(int(sys.argv[1]))
