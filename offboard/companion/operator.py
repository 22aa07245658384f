"""The operator's and the ground station's commands to a flight, as FlightManager takes them.

The first Ctrl-C (:meth:`OperatorCommands.request_land`) is answered in every phase:
waiting for the autopilot (CONNECT, CHECKS) the wait is cancelled and the flight ends
ABORTED at once; before lift-off it ends ABORTED (disarmed if armed); during lift-off the
autopilot lands; in a leg the vehicle brakes to rest from where it is, hovers there and
lands. The second (:meth:`~OperatorCommands.request_hold`) hands over to the autopilot's
hold; the third (:meth:`~OperatorCommands.abandon`) exits at once. A ground station's
commands (``offboard.companion.ground``) call :meth:`~OperatorCommands.pause`,
:meth:`~OperatorCommands.resume`, :meth:`~OperatorCommands.ground_land` and
:meth:`~OperatorCommands.ground_return`; what cannot be done raises ``Refused``.
:class:`OperatorCommands` is a part of ``offboard.companion.flight.FlightManager``.
"""

from __future__ import annotations

from offboard.companion.ground import Refused
from offboard.companion.phases import ENDED, PRE_ARM, Phase


class OperatorCommands:
    """Ctrl-C and the ground station's commands (FlightManager's)."""

    def request_land(self) -> None:
        """First Ctrl-C: stop the current leg, hover where the vehicle is, land (see the
        module docstring for each phase). Waiting for the autopilot (CONNECT, CHECKS), the
        wait is cancelled: the flight ends ABORTED at once."""
        self._land_requested = True
        if self.phase in PRE_ARM:
            self._cancel_sequence(f"operator stop in {self.phase.value}")

    def request_hold(self) -> None:
        """Second Ctrl-C: stop streaming and hand over to the autopilot's hold now. The
        hold command runs as one of the flight's own tasks, which :meth:`run` waits for:
        the flight ends (FAILSAFE) at once, and the command must not die with it. Before
        anything is armed there is no hold: the operator's stop."""
        if self.phase in PRE_ARM or self.phase is Phase.ENGAGE:  # (ENGAGE: the pilot's)
            self.request_land()
            return
        self._spawn(self._failsafe("operator asked for hold", land=False))

    def abandon(self) -> None:
        """Third Ctrl-C: stop at once, waiting for nothing (not a command's answer either);
        what was commanded stays commanded."""
        self.abandoned = True
        self._land_requested = True
        self._stop_streaming()
        for task in list(self._tasks):
            task.cancel()
        if self._guard_task is not None:
            self._guard_task.cancel()
        if self._in_sequence:  # (after it, run() only waits for the tasks just cancelled)
            self._cancel_sequence("operator exit", anywhere=True)

    def _cancel_sequence(self, why: str, anywhere: bool = False) -> None:
        """Cancel run()'s task where it waits: only in an interruptible wait (never in the
        middle of writing parameters or of a command that arms) unless ``anywhere``."""
        task = self._seq_task
        if task is not None and not task.done() and (self._interruptible or anywhere) \
                and self._cancelled_by is None:
            self._cancelled_by = why
            task.cancel()

    # -- ground-station commands (offboard.companion.ground): what happens, or Refused ------

    def _in_leg(self) -> bool:
        """Flying one of our references (after lift-off, before LAND)."""
        return self.phase in (Phase.TAKEOFF, Phase.TRANSFER, Phase.TRACK, Phase.HOVER) \
            and self._ref is not None and self._liftoff_t0 is None

    def pause(self) -> str:
        """MAV_CMD_DO_PAUSE_CONTINUE 0: slow the reference to a stop along its path."""
        if not self._in_leg():
            raise Refused(f"pause: not flying a trajectory (phase {self.phase.value})")
        if self._ref.paused:
            return "already paused"
        t = self._ramp_time()
        stop_s = self._ref.pause(t)
        where = self._ref.base.sample(self._ref.tau(t + stop_s)).position_m
        self.log(f"[{self.clock():10.3f}] pause: stopping along the path in {stop_s:.1f} s")
        return ("paused: stopping in {:.1f} s at {:.1f} {:.1f} {:.1f} m".format(stop_s, *where))

    def resume(self) -> str:
        """MAV_CMD_DO_PAUSE_CONTINUE 1: the reference picks up speed from where it is."""
        if not self._in_leg():
            raise Refused(f"continue: not flying a trajectory (phase {self.phase.value})")
        if not self._ref.paused:
            return "not paused: going on"
        ramp_s = self._ref.resume(self._ramp_time())
        self.log(f"[{self.clock():10.3f}] continue: back to speed in {ramp_s:.1f} s")
        return f"continuing: back to speed in {ramp_s:.1f} s"

    def ground_land(self) -> str:
        """MAV_CMD_NAV_LAND: as the operator's stop (:meth:`request_land`)."""
        if self.phase in ENDED or self.phase is Phase.LAND:
            raise Refused(f"land: flight already {self.phase.value}")
        self.request_land()
        if self._in_leg():
            return "landing: braking to rest where the vehicle is, hover, land"
        if self._liftoff_t0 is not None:
            return "landing: lift-off stopped, the autopilot lands"
        return "stopped before take-off: no flight"

    def ground_return(self) -> str:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: brake, return above the launch point, land there."""
        if not self._in_leg():
            return self.ground_land() + " (not airborne on a trajectory: no return leg)"
        if self._launch_m is None:  # pilot-engaged, the take-off not seen
            return self.ground_land() + " (no launch point: the pilot took off unseen)"
        self._return_requested = True
        self.request_land()
        return "returning: braking, then to the launch point at this height, land there"
