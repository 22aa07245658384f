"""The companion and the bundled plant in one process on virtual time.

:func:`run` runs a coroutine on an event loop whose clock jumps to the next timer whenever
nothing is ready, instead of waiting for it: the plant (``MavlinkServer.run``, which paces
itself by ``time.monotonic``) and the companion (every deadline, watchdog and stamp on
``time.monotonic`` or the loop's clock) see the same simulated time, and a 20 s flight
takes what its computation takes. ``time.monotonic`` reads the virtual clock while it runs.
The operating system's signals still arrive (the loop's wake-up pipe is polled), so a
SIGINT is the operator's Ctrl-C as in a real run.

They talk over ``inprocin://`` / ``inproc://`` links (``offboard.mavlink.transport
.InprocLink``): real MAVLink frames packed and parsed, no socket.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Coroutine
from typing import Any

from offboard.config.controller import load_controller_config
from sitl_plant.autopilot import make_autopilot
from sitl_plant.mavlink_link import MavlinkServer, parse_endpoints
from sitl_plant.physics import load_vehicle


class _VirtualSelector(selectors.DefaultSelector):
    """Polls the real file descriptors (the loop's wake-up pipe) without blocking; a wait
    with nothing ready advances the virtual clock by the wait instead."""

    def __init__(self, clock: list[float]) -> None:
        super().__init__()
        self._clock = clock

    def select(self, timeout: float | None = None):
        ready = super().select(0)
        if ready:
            return ready
        if timeout is None:
            raise RuntimeError("virtual time: nothing is scheduled and nothing can arrive "
                               "(every task waits on another): a deadlock")
        self._clock[0] += timeout
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    def __init__(self, start_s: float = 1000.0) -> None:
        self._virtual_s = [start_s]
        super().__init__(_VirtualSelector(self._virtual_s))

    def time(self) -> float:
        return self._virtual_s[0]


def run(coro: Coroutine[Any, Any, Any], monkeypatch) -> Any:
    """Run ``coro`` to its end on a :class:`VirtualTimeLoop`; ``time.monotonic`` is the
    loop's clock meanwhile (``monkeypatch``: pytest's, undone after the test)."""
    loop = VirtualTimeLoop()
    monkeypatch.setattr(time, "monotonic", loop.time)
    try:
        return loop.run_until_complete(coro)
    finally:
        loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()


class InprocPlant:
    """The bundled plant (``flavor``, flying ``vehicle``) sending to ``inproc://NAME``, as
    an autopilot sends to a companion's UDP port: the companion listens on :attr:`url`
    (``inprocin://NAME``) first, and :meth:`start` (inside the running loop) boots the
    autopilot, which may be later; :meth:`stop` at the end. ``params``: autopilot
    parameters set before it starts (NAME: value)."""

    def __init__(self, flavor: str, name: str = "plant", vehicle: str = "x390",
                 seed: int = 0, params: dict[str, float] | None = None, **kwargs) -> None:
        self.ap = make_autopilot(flavor, load_vehicle(vehicle), load_controller_config(), seed,
                                 **kwargs)
        for key, value in (params or {}).items():
            assert self.ap.set_param(key, value), key
        self.url = f"inprocin://{name}"
        self.server = MavlinkServer(self.ap, parse_endpoints([f"inproc://{name}"]))
        self._stop = asyncio.Event()
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        await self.server.start()
        self._task = asyncio.get_running_loop().create_task(self.server.run(self._stop))

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            await self._task
        self.server.close()
