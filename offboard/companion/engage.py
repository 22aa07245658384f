"""A flight the pilot engages (``offboard fly --pilot-engaged``), as PX4 and ArduPilot users
fly offboard: the pilot takes off in any mode, the companion streams, and the flight starts
when the pilot switches the vehicle to OFFBOARD (PX4) / GUIDED (ArduPilot), by an RC switch
or a ground station, from where the vehicle is.

    CONNECT -> CHECKS -> ENGAGE -> TRANSFER -> TRACK -> HOVER -> DONE

- ENGAGE: nothing is armed or switched by the companion. On PX4 it streams a hold where
  the vehicle is (the law at a reference fixed on the current position with zero velocity
  and the current heading, its observers reset every tick: nothing integrates while the
  pilot flies), so that PX4 may enter OFFBOARD (it needs a live stream, ``COM_OF_LOSS_T``)
  and, switched, flies a hold until the switch is seen: the mode is known from HEARTBEAT,
  1 Hz, so for up to a second PX4 flies this stream. On the ground, or disarmed, it streams
  zero thrust. On ArduPilot it streams nothing: GUIDED needs no stream to be entered and
  holds its position at entry by itself, and ArduCopter takes SET_ATTITUDE_TARGET in any
  GUIDED sub-mode (``ModeGuided::set_angle`` leaves the one it is in), so a stream would
  take over a pilot's GUIDED take-off. The flight engages on a switch *into*
  the mode seen while armed and in the air (EXTENDED_SYS_STATE IN_AIR, sent after the
  switch: :data:`LANDED_STATE_WAIT_S`) with fresh telemetry: a vehicle already in
  OFFBOARD / GUIDED when the companion starts (an ArduPilot GUIDED take-off) must be
  switched out and back; a switch on the ground is said and not taken.
- TRANSFER: brake from the vehicle's velocity, fly to where the track goes on (its start
  the first time), hover 1 s; the controller starts afresh. Its cruise measures the drag
  for the track's feasibility, as the take-off transfer does.
- TRACK from where it was left, from rest, up to speed along the path (the retimer's
  continue ramp, ``offboard.trajectory.retime``), then the final HOVER; at its end the
  autopilot's hold (LOITER / Hold): DONE, the pilot has the vehicle and lands it.
- A switch away in TRANSFER, TRACK or the final HOVER is the pilot taking over: streaming
  goes on (the hold above) and the flight goes back to ENGAGE, remembering where the track
  was; switching back resumes there with a new transfer. A switch away during an
  operator's stop or the envelope's brake yields as in any flight (YIELDED).
- The operator's stop (Ctrl-C) in ENGAGE ends the flight (ABORTED) and commands nothing:
  the pilot has the vehicle; a failsafe there (a geofence, a controller fault) likewise
  commands nothing. Once engaged, Ctrl-C, failsafes and ground-station commands are those
  of any flight (a return goes above where the vehicle stood in ENGAGE; when the companion
  never saw it on the ground, it lands where it is).

:class:`PilotEngaged` is a part of ``offboard.companion.flight.FlightManager``.
"""

from __future__ import annotations

import asyncio
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.drag import TransferDrag
from offboard.companion.phases import Phase
from offboard.control.rotation import q_to_euler
from offboard.mavlink.dialect import Flavor, Mode
from offboard.trajectory.base import Trajectory
from offboard.trajectory.hover import Hover
from offboard.trajectory.transfer import Brake, Chain, Transfer
from offboard.types import Reference, VehicleState

PILOT_LEGS = (Phase.TRANSFER, Phase.TRACK, Phase.HOVER)
LANDED_STATE_WAIT_S = 0.5
"""How long (s) a switch into our mode waits for a landed state sent after it (the
EXTENDED_SYS_STATE asked at 5 Hz) before it is judged on the last one: on ArduCopter SITL
a pilot's GUIDED take-off, BRAKE, GUIDED within a second was judged on the TAKEOFF state
sent before the BRAKE (said "on the ground", never engaged); GUIDED entered from BRAKE
is IN_AIR (ArduCopter ``GCS_MAVLINK_Copter::landed_state``: taking off only in GUIDED's
take-off sub-mode, which its entry leaves)."""
"""Where a switch away is the pilot taking over (back to ENGAGE), when ``_pilot_leg``."""


class PilotEngaged:
    """The pilot-engaged sequence (module docstring; FlightManager's)."""

    _pilot_leg = False  # in one of the legs a switch away returns to ENGAGE from
    _resume_tau_s: float | None = 0.0  # the track's own time to go on from; None: flown

    def _our_mode_name(self) -> str:
        return "GUIDED" if self.session.status.flavor is Flavor.ARDUPILOT else "OFFBOARD"

    def _engage_stream(self) -> str:
        if self.session.status.flavor is Flavor.ARDUPILOT:
            return "streaming nothing (GUIDED holds by itself at entry)"
        return "streaming a hold where the vehicle is"

    def _hold_setpoint(self, state: VehicleState, dt_s: float):
        """ENGAGE's stream: (rates, thrust) of a hold at the vehicle's position and heading,
        the law started afresh (nothing integrates while the pilot flies); zero thrust on
        the ground or disarmed; None (nothing sent): on ArduPilot, or if the law gives
        nothing finite."""
        st = self.session.status
        if st.flavor is Flavor.ARDUPILOT:
            return None  # GUIDED needs no stream, and would take it (module docstring)
        if not (st.armed and st.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR):
            return (0.0, 0.0, 0.0), 0.0
        yaw = q_to_euler(state.attitude_q)[2]
        self.controller.reset()
        try:
            sp = self.controller.update(state, Reference(0.0, state.position_m, yaw_rad=yaw),
                                        dt_s)
        except Exception:  # any fault: nothing sent (engaging needs a stream)
            return None
        rates, thrust = sp.body_rates_rad_s, sp.thrust_normalized
        if not all(map(math.isfinite, (*rates, thrust))):
            return None
        return rates, thrust

    async def _pilot_flight(self) -> Phase:
        """After CHECKS: ENGAGE, then TRANSFER, TRACK and HOVER as the pilot allows
        (module docstring); the final phase."""
        self._enter(Phase.ENGAGE, f"{self._engage_stream()}; waiting for the pilot to "
                    f"switch to {self._our_mode_name()} in the air")
        self._streaming = True
        self._last_send_s = self.clock()
        self._guard_task = asyncio.get_running_loop().create_task(self._guard())
        track: Trajectory | None = None  # decided after the first transfer (its drag)
        end = self.trajectory.sample(self.trajectory.duration_s + 1.0)
        while True:
            if not await self._await_pilot():
                return self.phase
            resume = self._resume_tau_s
            self._last_send_s = self.clock()  # (ArduPilot: nothing was streamed in ENGAGE)
            base = track or self.trajectory
            target = base.sample(resume) if resume is not None else end
            where = ("start" if resume == 0.0 else "end" if resume is None
                     else f"{resume:.1f} s")
            self._fly(Phase.TRANSFER, self._transfer_to(target, measure=track is None),
                      f"engaged by the pilot: to the track's {where}")
            if not await self._pilot_leg_done():
                if self.phase is Phase.ENGAGE:
                    continue
                return self.phase
            if track is None:
                track, decided = self._track_to_fly()
                self._transfer_drag = None  # measured: no more samples
                if track is None:
                    return await self._refuse_track(decided)
                if decided:
                    self.log(f"feasibility: {decided}")
            if resume is not None:
                self._fly(Phase.TRACK, track, f"from {resume:.1f} s of the track"
                          if resume else "", from_tau_s=resume)
                if not await self._pilot_leg_done():
                    if self.phase is Phase.ENGAGE:
                        continue
                    return self.phase
                self._resume_tau_s = None
            self._fly(Phase.HOVER, Hover(end.position_m, self.opt.hover_s, end.yaw_rad))
            if not await self._pilot_leg_done():
                if self.phase is Phase.ENGAGE:
                    continue
                return self.phase
            self._stop_streaming()
            # ended first, as a failsafe is: the guard must not take the hold for a switch
            self._enter(Phase.DONE, "the autopilot's hold: the pilot has the vehicle")
            await self._safe_hold(land=False)
            return self.phase

    def _transfer_to(self, target: Reference, measure: bool) -> Chain:
        """Brake from the vehicle's velocity, fly to ``target``'s position at the take-off
        speed, hover 1 s there (its heading from the start)."""
        o = self.opt
        state = self.session.intake.state()
        yaw = target.yaw_rad
        brake = Brake(state.position_m, state.velocity_m_s, o.brake_accel_m_s2, yaw)
        legs: list[Trajectory] = [brake]
        away_m = math.dist(brake.stop_m, target.position_m)
        if away_m > 0.1:
            legs.append(Transfer(brake.stop_m, target.position_m, o.takeoff_speed_m_s,
                                 o.takeoff_accel_m_s2, yaw))
            if measure:  # its cruise measures the drag (offboard.companion.drag)
                leg = legs[-1]
                peak = max(math.hypot(*leg.sample(leg.duration_s * i / 50).velocity_m_s[:2])
                           for i in range(51))
                self._transfer_drag = TransferDrag(max(2.0, 0.7 * peak))
        legs.append(Hover(target.position_m, 1.0, yaw))
        speed = math.sqrt(sum(v * v for v in state.velocity_m_s))
        self.log(f"transfer: braking from {speed:.1f} m/s, {away_m:.1f} m to the track, "
                 f"hover 1 s")
        return Chain(legs)

    async def _pilot_leg_done(self) -> bool:
        """One of the pilot-engaged legs to its end (True), or False: the pilot took over
        (phase ENGAGE) or the flight ended. The operator's stop, the envelope and a return
        are handled as in any flight (each ends the flight: False)."""
        self._envelope.reset()
        self._guarding = self._pilot_leg = True
        done = await self._wait_reference_done()
        self._guarding = self._pilot_leg = False
        if not done:
            return False
        if self._envelope_trip is not None:
            await self._envelope_stop()
            return False
        if self._land_requested:
            await self._operator_stop()
            if self.phase in PILOT_LEGS:
                await self._land("autopilot LAND")
            return False
        return True

    def _pilot_took_over(self, mode_name: str) -> None:
        """The watchdog saw a switch away in a pilot-engaged leg: back to ENGAGE, where the
        track was remembered; the stream goes on (the hold)."""
        if self.phase is Phase.TRACK and self._ref is not None:
            self._resume_tau_s = self._ref.tau(self._ramp_time())
        self._guarding = self._pilot_leg = False
        where = ("the track's start" if self._resume_tau_s == 0.0 else
                 "the final hover" if self._resume_tau_s is None else
                 f"{self._resume_tau_s:.1f} s of the track")
        self._enter(Phase.ENGAGE, f"mode changed to {mode_name}: the pilot has it; "
                    f"{self._engage_stream()}; a switch back resumes from {where}")

    async def _await_pilot(self) -> bool:
        """ENGAGE until the pilot's switch into our mode in the air (True), or the flight
        ends (False: the operator's stop, ABORTED, commanding nothing)."""
        s = self.session
        st = s.status
        switched_out = st.mode is not Mode.OFFBOARD
        if not switched_out:
            self.log(f"the vehicle is in {self._our_mode_name()} already: switch to another "
                     f"mode and back to start the flight")
        said_ground = said_stale = False
        switch_seen_s = None  # when the switch into our mode was seen
        while True:
            if self.phase is not Phase.ENGAGE:
                return False
            if self._land_requested:
                self._stop_streaming()
                self._enter(Phase.ABORTED, "operator stop while waiting for the pilot: "
                            "nothing commanded, the pilot has the vehicle")
                return False
            if st.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:  # a return's launch point
                state = s.intake.state()
                if state is not None:
                    self._launch_m = state.position_m
            if st.mode is not Mode.OFFBOARD:
                switched_out, said_ground, said_stale = True, False, False
                switch_seen_s = None
            elif switched_out:
                now = self.clock()
                if switch_seen_s is None:
                    switch_seen_s = now
                if st.landed_state_s < switch_seen_s and \
                        now - switch_seen_s < LANDED_STATE_WAIT_S:
                    pass  # the landed state from before the switch: wait for a newer one
                elif not (st.armed and st.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR):
                    if not said_ground:
                        self.log(f"{self._our_mode_name()} on the ground (landed state "
                                 f"{st.landed_state}): the companion engages in the air "
                                 "only; take off in another mode and switch again")
                        said_ground = True
                    switched_out, switch_seen_s = False, None
                elif s.intake.age_s(now) > self.opt.stale_s:
                    if not said_stale:
                        self.log("switched, but the telemetry is stale: not engaging yet")
                        said_stale = True
                else:
                    return True
            await asyncio.sleep(0.01)
