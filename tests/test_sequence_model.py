"""The flight sequence walked exhaustively: every operator, ground-station, link and
autopilot event at every wait of a flight, and the invariants that hold whatever happened.

Each case is one `offboard fly` (``offboard.companion.app.fly``, the whole application:
signal handling, links, sequence, summary) against the bundled plant in the same process
on virtual time (``tests/virtual_time.py``: a 15 s flight takes about 2 s), over real
MAVLink frames. A thin script between the two (:class:`Script`) records what the autopilot
received and does one thing to it when the flight enters the wait under test:

- ``ctrl_c`` / ``ctrl_c_twice``: SIGINT to this process (twice: 0.3 s apart), as the
  operator's Ctrl-C; ``sigterm``: a service manager's stop (systemd), the autopilot's hold;
- ``gcs_land`` / ``gcs_pause``: a ground station's MAV_CMD_NAV_LAND, or DO_PAUSE_CONTINUE
  pause and 0.5 s later continue, to the companion (system 1 component 191) through the
  autopilot's routing;
- ``telemetry_loss``: the autopilot sends nothing for 0.5 s (five times the watchdog's
  100 ms);
- ``refused`` / ``lost`` / ``late_ack``: the next flight command (arm, mode, land) is
  answered DENIED, or vanishes, or is obeyed with its ACK 1.5 s late (the companion's
  retry after 1 s crosses it);
- ``pilot_mode``: the pilot switches the autopilot to position control (its RC switch).

Invariants (issue 16, item 6): the result is the terminal phase the sequence reached;
once the flight has ended nothing is armed, no mode is asked for and nothing is streamed;
at its end the vehicle is disarmed, in the autopilot's hold / land / return, or handed to
the pilot (YIELDED); every step is in the sequence's table; Ctrl-C is answered within
100 ms (SIGTERM too); the flight ends (no wait hangs).

What the walk found, fixed where it was: a Ctrl-C in CHECKS waited 2.2 s for the checks
to end (Python 3.11's ``asyncio.wait_for`` drops a cancellation that comes in the loop
pass of the answer); in OFFBOARD, 0.5 s (PX4's refusal before 1 s of stream was retried
after a plain sleep); a second Ctrl-C in the autopilot's LAND held the vehicle, then
waited 60 s for a disarm and reported ``failed``.
"""

from __future__ import annotations

import asyncio
import os
import signal

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.app import FlyArgs, fly
from offboard.companion.phases import ENDED, Phase, unexpected_steps
from offboard.mavlink.dialect import Mode
from tests.plant_process import FAST_LANDING_PARAMS, PLANT_LATE_LIMIT_S
from tests.virtual_time import InprocPlant, run

PROFILE = """
[profile]
name = "model_hover"
description = "a 1 s hover 1.5 m up: the shortest flight with every phase"
[trajectory]
type = "hover"
position_m = [0.0, 0.0, -1.5]
duration_s = 1.0
[airframe]
mass_kg = 1.2
[sensors]
outlier_probability = 0.0
"""
FLIGHT_LIMIT_S = 120.0  # virtual: a flight that has not ended by then hangs in a wait
ANSWER_S = 0.1
HOLDING = (Mode.HOLD, Mode.LAND, Mode.RTL)
FLIGHT_COMMANDS = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE,
                   mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM

WAITS = {
    "px4": ["connect", "checks", "prime", "arm", "offboard", "takeoff", "track", "hover",
            "land"],
    "ardupilot": ["connect", "checks", "prime", "arm", "takeoff", "track", "hover", "land"],
}
EVENTS = ["ctrl_c", "ctrl_c_twice", "sigterm", "gcs_land", "gcs_pause", "telemetry_loss",
          "refused", "lost", "late_ack", "pilot_mode"]


class Script:
    """Between the plant's link and its autopilot: records (virtual time) what the
    autopilot was sent, and does the event to the next flight command when told."""

    def __init__(self, plant: InprocPlant) -> None:
        self.plant = plant
        self.setpoints: list[float] = []  # SET_ATTITUDE_TARGET arrivals
        self.commands: list[tuple[float, int, float]] = []  # (t, command, param1)
        self.next_command: str | None = None  # "refused" | "lost" | "late_ack"
        server = plant.server
        self._on_message, self._ack = server._on_message, server._ack
        server._on_message = self._message  # (before server.start(): the link's callback)
        self._late = False

    @staticmethod
    def now() -> float:
        return asyncio.get_running_loop().time()

    def _message(self, msg, peer) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            self.setpoints.append(self.now())
        elif kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            command = mavlink.MAV_CMD_DO_SET_MODE if kind == "SET_MODE" else msg.command
            param1 = float(msg.base_mode if kind == "SET_MODE" else msg.param1)
            if command in FLIGHT_COMMANDS:
                self.commands.append((self.now(), command, param1))
                action, self.next_command = self.next_command, None
                if action == "lost":
                    return
                if action == "refused":
                    link = self.plant.server.links[peer]
                    self._ack(link, msg, command, mavlink.MAV_RESULT_DENIED)
                    return
                self._late = action == "late_ack"
        self._on_message(msg, peer)
        self._late = False

    def ack(self, link, msg, command: int, result: int) -> None:
        if self._late:
            asyncio.get_running_loop().call_later(1.5, self._ack, link, msg, command, result)
        else:
            self._ack(link, msg, command, result)

    def install(self) -> None:
        self.plant.server._ack = self.ack

    def from_ground_station(self, command: int, param1: float = 0.0) -> None:
        """A ground station's COMMAND_LONG to the companion, routed by the autopilot."""
        gcs = mavlink.MAVLink(None, 255, 190)
        frame = gcs.command_long_encode(1, 191, command, 0, param1, 0, 0, 0, 0, 0, 0).pack(gcs)
        for link in self.plant.server.links.values():
            link.peer.send_bytes(frame)


def _ctrl_c(steps: list) -> tuple[float, int]:
    """SIGINT now: (when, how many steps the flight had taken by then)."""
    os.kill(os.getpid(), signal.SIGINT)
    return asyncio.get_running_loop().time(), len(steps)


def _inject(event: str, script: Script, presses: list, steps: list, task) -> None:
    loop = asyncio.get_running_loop()
    ap = script.plant.ap
    if event == "ctrl_c":
        presses.append(_ctrl_c(steps))
    elif event == "ctrl_c_twice":
        presses.append(_ctrl_c(steps))
        # (a second press after the flight's end would hit Python's default handler)
        loop.call_later(0.3, lambda: task.done() or presses.append(_ctrl_c(steps)))
    elif event == "sigterm":  # a service manager's stop: answered as a second Ctrl-C
        os.kill(os.getpid(), signal.SIGTERM)
        presses.append((loop.time(), len(steps)))
    elif event == "gcs_land":
        script.from_ground_station(mavlink.MAV_CMD_NAV_LAND)
    elif event == "gcs_pause":
        script.from_ground_station(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0.0)
        loop.call_later(0.5, script.from_ground_station, mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 1.0)
    elif event == "telemetry_loss":
        from offboard.config.faults import FaultEvent, FaultKind

        ap.schedule_fault(FaultEvent(FaultKind.TELEMETRY_DROPOUT, ap.t_s, 0.5))
    elif event in ("refused", "lost", "late_ack"):
        script.next_command = event
    elif event == "pilot_mode":
        ap.set_mode(Mode.POSCTL)
    else:
        raise AssertionError(event)


async def _case(flavor: str, wait: str, event: str, tmp_path):
    profile = tmp_path / "model_hover.toml"
    profile.write_text(PROFILE)
    plant = InprocPlant(flavor, name=f"{flavor}-{wait}-{event}", params=FAST_LANDING_PARAMS[flavor])
    script = Script(plant)
    script.install()
    presses: list[tuple[float, int]] = []
    injected: list[float] = []
    steps: list[str] = []  # the "[t] phase X" lines, one per step of the sequence
    loop = asyncio.get_running_loop()

    # CONNECT: when the companion says it waits for a HEARTBEAT (the autopilot boots 3 s
    # after the companion starts); else when the flight enters the phase
    marker = "waiting up to" if wait == "connect" else f"] phase {wait}"

    def log(line: str) -> None:
        if line.startswith("[") and "] phase " in line:
            steps.append(line)
        if not injected and marker in line:
            injected.append(loop.time())
            loop.call_soon(_inject, event, script, presses, steps, task)

    args = FlyArgs(plant.url, str(profile), log_dir=str(tmp_path / "logs"), configure=True,
                   startup_timeout_s=30.0, prime_s=0.3, late_limit_s=PLANT_LATE_LIMIT_S)
    task = loop.create_task(fly(args, log=log))
    await asyncio.sleep(3.0 if wait == "connect" else 0.05)  # the companion listens first
    if not task.done():  # (stopped while waiting for the autopilot: it never boots)
        await plant.start()
    try:
        summary = await asyncio.wait_for(task, FLIGHT_LIMIT_S)
        end = {"armed": plant.ap.armed, "mode": plant.ap.mode}
    finally:
        await plant.stop()
    return summary, script, presses, injected, end


def _check(flavor: str, wait: str, event: str, out) -> None:
    s, script, presses, injected, end = out
    transitions = s["transitions"]
    why = (s["result"], s.get("error"), transitions)
    assert injected, f"the flight never reached {wait}: {why}"
    assert not unexpected_steps(transitions), why
    assert Phase(s["result"]) in ENDED and s["result"] == transitions[-1][1], why
    ended_s = transitions[-1][0] + 0.001  # (stamps rounded to 1 ms)
    # nothing armed, no mode asked for, nothing streamed after the end
    late = [c for c in script.commands if c[0] > ended_s
            and (c[1] == mavlink.MAV_CMD_DO_SET_MODE or (c[1] == ARM and c[2] == 1.0))]
    assert not late, (late, why)
    streamed = [t for t in script.setpoints if t > ended_s]
    assert not streamed, (f"{len(streamed)} setpoints after the end", why)
    if event == "sigterm" and wait == "land":  # a service stop leaves the landing alone
        assert end["mode"] is Mode.LAND, (end, why)
    # the vehicle is disarmed, in the autopilot's hold / land / return, or the pilot's
    assert (not end["armed"] or end["mode"] in HOLDING
            or (s["result"] == "yielded" and end["mode"] is Mode.POSCTL)), (end, why)
    # Ctrl-C is answered within 100 ms by the sequence's next step (in the autopilot's own
    # landing, or once ended, there is none to take)
    for pressed, taken in presses:
        phase_then = transitions[taken - 1][1] if taken else "connect"
        if phase_then in ("land", *(p.value for p in ENDED)):
            continue
        assert len(transitions) > taken, (pressed, why)
        assert transitions[taken][0] - pressed <= ANSWER_S, (pressed, why)


@pytest.mark.parametrize("event", EVENTS)
@pytest.mark.parametrize(("flavor", "wait"),
                         [(f, w) for f in ("px4", "ardupilot") for w in WAITS[f]])
def test_every_event_at_every_wait_keeps_the_invariants(flavor, wait, event, tmp_path,
                                                        monkeypatch):
    _check(flavor, wait, event, run(_case(flavor, wait, event, tmp_path), monkeypatch))
