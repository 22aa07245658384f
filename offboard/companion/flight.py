"""Flight manager: the companion's flight sequence and its watchdog.

The manager is three parts, one module each:

- the sequence (here): connect, checks, prime, arm, take-off, track, hover, land, each
  step one of :data:`offboard.companion.phases.TRANSITIONS` (the phases, the table, the
  terminal phases and the errors that end a flight are in ``offboard.companion.phases``),
  each transition logged (``FlightManager.transitions``); the guard task that owns the
  watchdog from PRIME to the end (stale telemetry, a stalled loop, someone else's mode
  change), whatever the sequence awaits; the envelope guard in our legs; the track's
  feasibility against the drag given, assumed or measured in the take-off transfer;
- the operator's and the ground station's commands (``offboard.companion.operator``:
  Ctrl-C once, twice, three times; pause, continue, land, return);
- the per-tick law and its statistics (``offboard.companion.tick``: one controller update
  per new sample, in the receive path).

The exits: ``FAILSAFE`` (stale telemetry, a stalled loop or a geofence breach: stop
streaming, command the autopilot's hold, then land if configured), ``YIELDED`` (someone
else changed the mode: stop streaming at once, do nothing else), ``FAILED`` (a check or
command refused; nothing was armed, or the vehicle is handed to the autopilot's hold) and
``ABORTED`` (the operator stopped before lift-off: disarmed if it was armed; the envelope
guard; a track refused). A terminal phase (``ENDED``) is final: ``_enter`` out of one
raises :class:`FlightEnded`, which stops the sequence where it is (a failsafe or yield
from the guard task ends the flight while the sequence awaits something), and no command
is sent after it. Every leg is played through :class:`~offboard.trajectory.retime.Retimed`
so that a pause slows the reference along its own path and a continue re-times it.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion import link_budget
from offboard.companion.drag import DragModel, TransferDrag, assumed_drag_n_s2_m2
from offboard.companion.engage import PILOT_LEGS, PilotEngaged
from offboard.companion.envelope import EnvelopeGuard
from offboard.companion.inner_loop import InnerLoop, InnerLoopError, prepare_inner_loop
from offboard.companion.operator import OperatorCommands
from offboard.companion.phases import (  # noqa: F401 - the flight's API, here as before
    ENDED,
    FLYING,
    PRE_ARM,
    TRANSITIONS,
    FlightEnded,
    FlightError,
    Phase,
    unexpected_steps,
)
from offboard.companion.readiness import PX4_READY_STATES, estimator_waits, px4_needs_our_stream
from offboard.companion.tick import (  # noqa: F401
    LATE_WINDOW,
    TRACE_COLUMNS,
    ControlTick,
    LoopStats,
    late_limit_s,
)
from offboard.companion.trace import TraceWriter
from offboard.companion.vehicle import CommandError, ParamError, VehicleSession, texts_since
from offboard.config.geofence import Geofence
from offboard.config.profile import Envelope
from offboard.control.cascade import PositionController
from offboard.control.thrust_model import ThrustModel
from offboard.control.velocity_blend import DEFAULT_VELOCITY_CROSSOVER_RAD_S, ConsistentVelocity
from offboard.mavlink.dialect import Flavor, Mode
from offboard.trajectory import Hover, Limits, Trajectory, check_feasibility
from offboard.trajectory.feasibility import G_M_S2
from offboard.trajectory.retime import Retimed
from offboard.trajectory.slowed import Slowed, ThrustEnvelope
from offboard.trajectory.transfer import Brake, Chain, Transfer

HEALTH_RATE_HZ = 2.0
MODE_WATCH_HZ = 10.0
"""HEARTBEAT asked at this rate (ArduPilot) so that a pilot's mode change is seen within
0.1 s, not 1 s: ArduCopter SITL sends it at 10 Hz when asked; PX4 SITL refuses a HEARTBEAT
interval (MAV_RESULT_FAILED, measured), so there it stays 1 Hz."""


TRANSFER_MIN_M = 0.1
"""Take-off: a start this near (m) to the point above the lift-off is the climb's end; no
transfer leg (it would hover 1 s in place before the hover)."""



@dataclass
class FlightOptions:
    rate_hz: float = 250.0
    stale_s: float = 0.1
    imu_stale_s: float = 0.2  # HIGHRES_IMU: the acceleration of e_a (watchdog from PRIME)
    min_telemetry_hz: float = 100.0
    link_baud: int | None = None
    """The vehicle link's baud rate when it is a serial port: the streams asked for are
    fitted to it (``offboard.companion.link_budget``), or the flight is refused."""
    link_signed: bool = False  # (its frames carry a signature: 13 bytes more each)
    late_limit_s: float | None = None
    """A setpoint sent more than this (s) after its telemetry arrived is late (the
    computer's own delay, the time in the socket included); when over ``LATE_FRACTION`` of
    the last ``LATE_WINDOW`` ticks are, the loop is too slow to fly: failsafe. None: from the
    inner loop (``late_limit_s``: shaped or not)."""
    land_on_failsafe: bool = True
    configure: bool = False
    prime_s: float = 1.2
    takeoff_speed_m_s: float = 5.0
    takeoff_accel_m_s2: float = 4.0
    liftoff_thrust_factor: float = 1.25  # x hover thrust while waiting to leave the ground
    liftoff_ramp_s: float = 1.0  # thrust ramp from 0 to that
    liftoff_height_m: float = 0.3  # risen this far (or climbing at liftoff_speed): airborne
    liftoff_speed_m_s: float = 0.3
    liftoff_timeout_s: float = 10.0
    hover_s: float = 2.0
    brake_accel_m_s2: float = 6.0  # an operator's stop, a pause: peak deceleration to rest
    return_speed_m_s: float = 5.0  # a ground station's return to launch
    connect_timeout_s: float = 180.0  # waiting for the autopilot's first HEARTBEAT
    startup_timeout_s: float = 180.0  # waiting for its estimator (readiness)
    startup_report_s: float = 10.0  # how often the wait is reported when nothing changes
    land_timeout_s: float = 60.0
    geofence: Geofence | None = None
    envelope: Envelope = Envelope()  # the guard in flight (offboard.companion.envelope)
    limits: Limits | None = None  # checked on the whole trajectory before flight
    drag_coefficient_n_s2_m2: float = 0.0  # the airframe's, for the feasibility check
    linear_drag_n_s_m: float = 0.0  # likewise
    drag_given: bool = True
    """False: the airframe gave no drag; the check assumes a conservative one until the
    take-off transfer has measured it (``offboard.companion.drag``)."""
    max_slow_down: float = 2.0
    """The track may be flown up to this many times slower to fit the thrust the drag
    leaves (same path); beyond, it is refused."""
    thrust_headroom: float = 0.9
    """Fraction of the maximum thrust the feasibility check lets the trajectory use: the
    rest is the mixer's room for attitude control (both autopilots give attitude priority
    over collective thrust when motors saturate)."""
    status_period_s: float = 1.0
    velocity_crossover_rad_s: float = DEFAULT_VELOCITY_CROSSOVER_RAD_S
    """The velocity the controller gets is the autopilot's above this (rad/s) and the rate
    of change of its position below (``offboard.control.velocity_blend``); 0: as sent."""
    pilot_engaged: bool = False
    """The pilot takes off and engages the flight by switching to OFFBOARD / GUIDED in the
    air; a switch away hands it back, a switch back resumes (``offboard.companion.engage``);
    at the end the autopilot's hold."""
    dry_run: bool = False
    """Stop after CHECKS (phase CHECKED): everything before arming is checked against the
    live autopilot, no parameter is written (``configure`` reports what it would set)."""


class FlightManager(OperatorCommands, PilotEngaged, ControlTick):
    def __init__(
        self,
        session: VehicleSession,
        trajectory: Trajectory,
        make_controller: Callable[[ThrustModel, InnerLoop], PositionController],
        mass_kg: float,
        options: FlightOptions | None = None,
        trace: TraceWriter | None = None,
        clock: Callable[[], float] | None = None,  # default: time.monotonic
        log: Callable[[str], None] = print,
    ) -> None:
        self.session = session
        self.trajectory = trajectory
        self.make_controller = make_controller
        self.mass_kg = mass_kg
        self.opt = options or FlightOptions()
        self.trace = trace
        self.clock = clock if clock is not None else time.monotonic
        self.log = log
        self.phase = Phase.CONNECT
        self.transitions: list[tuple[float, Phase, str]] = []
        self.stats = LoopStats()
        self.controller: PositionController | None = None
        self.thrust_model: ThrustModel | None = None
        self.inner_loop: InnerLoop | None = None
        self._liftoff_t0: float | None = None  # set while lifting off
        self._streaming = False
        self._ref: Retimed | None = None
        self._launch_m: tuple[float, float, float] | None = None  # where lift-off began
        self._return_requested = False
        self._ref_t0 = 0.0
        self._credit = 1.0
        self._tasks: set[asyncio.Task] = set()
        self._last_sample_t = None  # sample time of the last update
        self._last_tick_t = None  # sample time of the last sample seen
        self._last_send_s = -math.inf
        self._late: collections.deque[int] = collections.deque(maxlen=LATE_WINDOW)
        self._late_count = 0  # late ticks in _late (tick._too_late)
        self._late_limit_s = math.inf  # set in CHECKS, from the inner loop
        self._land_requested = False
        self._guard_task: asyncio.Task | None = None
        self._land_gap_logged = False  # a telemetry gap in LAND is said once
        self._ours_seen_s = math.inf  # the last HEARTBEAT showing our mode (arrival, local)
        self._track_rows: list[tuple[float, tuple, tuple, float]] = []  # t, ref, pos, rx
        self._velocity = ConsistentVelocity(self.opt.velocity_crossover_rad_s)
        self._seq_task: asyncio.Task | None = None  # run()'s task
        self._in_sequence = False  # run() is in the sequence (not yet in its clean-up)
        self.abandoned = False  # the operator's third Ctrl-C: exit, waiting for nothing
        self._envelope = EnvelopeGuard(self.opt.envelope)
        self._guarding = False  # in one of our planned legs: the envelope guard runs
        self._envelope_trip: str | None = None  # why the guard ended the legs
        self._interruptible = False  # the sequence waits where a stop may cancel it
        self._cancelled_by: str | None = None  # why run()'s task was cancelled (ours)
        self._thrust_env: ThrustEnvelope | None = None  # the track's, for re-checks
        self._drag: DragModel | None = None  # given or assumed (CHECKS)
        self._transfer_drag: TransferDrag | None = None  # measured in the take-off
        self.drag_used: DragModel | None = None  # what the track was checked against
        self.track_speed_factor = 1.0  # > 1: the track flown that many times slower
        session.on_state = self._on_state

    # -- phases ----------------------------------------------------------------------------

    def _enter(self, phase: Phase, why: str = "") -> None:
        """Go to ``phase``; from a terminal phase (ENDED) nothing goes anywhere: FlightEnded
        stops the sequence that tried."""
        if self.phase in ENDED:
            raise FlightEnded(self.phase)
        if phase not in TRANSITIONS[self.phase]:
            self.log(f"unexpected transition {self.phase.value} -> {phase.value}")
            if phase not in ENDED:  # a step forward the table does not have: stop here
                self._stop_streaming()
                self._record(Phase.FAILED, f"internal error: {self.phase.value} -> "
                             f"{phase.value} is not a transition of the sequence")
                if self.session.status.armed:
                    self._spawn(self._safe_hold(self.opt.land_on_failsafe))
                raise FlightEnded(self.phase)
        self._record(phase, why)

    def _record(self, phase: Phase, why: str) -> None:
        self.phase = phase
        t = self.clock()
        self.transitions.append((t, phase, why))
        self.log(f"[{t:10.3f}] phase {phase.value}{': ' + why if why else ''}")

    async def run(self) -> Phase:
        """Fly; return the final phase (DONE on success)."""
        self._seq_task = asyncio.current_task()
        self._in_sequence = True
        try:
            return await self._run()
        except FlightEnded:
            return self.phase
        except asyncio.CancelledError:
            why = self._cancelled_by
            if why is None:  # not ours: whoever cancelled the flight gets it
                raise
            self._seq_task.uncancel()
            self._stop_streaming()
            if self.phase not in ENDED:
                self._enter(Phase.FAILSAFE if why == "operator exit" else Phase.ABORTED, why)
            return self.phase
        finally:
            self._interruptible = self._in_sequence = False
            guard = self._guard_task
            if guard is not None and not guard.done():
                if self.phase in ENDED:  # let its failsafe (hold, land) finish: it exits then
                    with contextlib.suppress(asyncio.CancelledError):
                        await guard
                else:
                    guard.cancel()
            if self._tasks:  # failsafes from the receive path (geofence, bad setpoint), holds
                await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _run(self) -> Phase:
        s = self.session
        if self._land_requested:
            return await self._abort("before connecting")
        self._interruptible = True  # waiting for the autopilot: a stop cancels the wait
        try:
            st = await s.wait_heartbeat(min(2.0, self.opt.connect_timeout_s))
        except TimeoutError:
            self.log(f"waiting up to {self.opt.connect_timeout_s:g} s for the autopilot's "
                     "HEARTBEAT")
        try:
            st = await s.wait_heartbeat(self.opt.connect_timeout_s)
        except TimeoutError:
            raise FlightError(Phase.CONNECT, "no autopilot HEARTBEAT within "
                              f"{self.opt.connect_timeout_s:g} s") from None
        self._enter(Phase.CHECKS, f"{st.flavor.value} system {st.system_id}, mode "
                    f"{st.mode.value if st.mode else st.custom_mode}")
        try:
            await self._checks()
        except BaseException:
            self._stop_streaming()  # the idle stream for PX4's checks, if any
            raise
        finally:
            self._interruptible = False
        if self._land_requested:  # the operator stopped while parameters were written
            return await self._abort("in checks")
        if self.opt.dry_run:
            self._stop_streaming()
            would = ", ".join(f"{c.name} {c.old:g} -> {c.new:g}" for c in self.inner_loop.changes)
            self._enter(Phase.CHECKED, "every pre-arm check passed, not armed"
                        + (f"; --configure would set {would}" if would else ""))
            return self.phase
        if self.opt.pilot_engaged:
            return await self._pilot_flight()
        self._enter(Phase.PRIME, f"streaming setpoints for {self.opt.prime_s:.1f} s")
        self._streaming = True
        self._last_send_s = self.clock()  # the stall check counts from here
        self._guard_task = asyncio.get_running_loop().create_task(self._guard())
        if not await self._watched_sleep(self.opt.prime_s):
            return await self._abort("in prime") if self.phase is Phase.PRIME else self.phase
        self._check_stream_alive(Phase.PRIME)
        if st.flavor is Flavor.ARDUPILOT:
            await self._enter_offboard()
            if self._land_requested:
                return await self._abort("before arming")
            self._enter(Phase.ARM)
            await self._cmd(Phase.ARM, s.arm(True))
        else:
            self._enter(Phase.ARM)
            await self._cmd(Phase.ARM, s.arm(True))
            if self.phase in ENDED or self._land_requested:
                return await self._abort("armed, on the ground")
            self._enter(Phase.OFFBOARD)
            await self._enter_offboard()
        if self.phase in ENDED or self._land_requested:
            return await self._abort("armed, on the ground")
        if not await self._lift_off():
            return self.phase
        if self._land_requested:  # stopped during lift-off: the autopilot lands
            return await self._land("operator stop during lift-off")
        state = s.intake.state()
        start = self.trajectory.sample(0.0)
        climb = (state.position_m[0], state.position_m[1], start.position_m[2])
        away_m = math.dist(climb, start.position_m)
        speed, accel = self.opt.takeoff_speed_m_s, self.opt.takeoff_accel_m_s2
        if away_m <= TRANSFER_MIN_M:  # the climb ends at the start: no step into the hover
            legs = [Transfer(state.position_m, start.position_m, speed, accel, start.yaw_rad)]
            transfer_s = 0.0
        else:  # (a transfer lasts at least 1 s, however short)
            legs = [Transfer(state.position_m, climb, speed, accel, start.yaw_rad),
                    Transfer(climb, start.position_m, speed, accel, start.yaw_rad)]
            transfer_s = legs[1].duration_s
        legs.append(Hover(start.position_m, 1.0, start.yaw_rad))
        if transfer_s > 0.0:  # its cruise measures the drag (the climb and hover do not)
            peak = max(math.hypot(*legs[1].sample(legs[1].duration_s * i / 50).velocity_m_s[:2])
                       for i in range(51))
            self._transfer_drag = TransferDrag(max(2.0, 0.7 * peak))
        self.log(f"take-off: climb {legs[0].duration_s:.2f} s, transfer "
                 f"{transfer_s:.2f} s to the start {away_m:.1f} m away, hover 1 s")
        takeoff = Chain(legs)
        end = self.trajectory.sample(self.trajectory.duration_s + 1.0)
        for phase, ref in ((Phase.TAKEOFF, takeoff), (Phase.TRACK, self.trajectory),
                           (Phase.HOVER, Hover(end.position_m, self.opt.hover_s,
                                               end.yaw_rad))):
            if phase is Phase.TRACK:
                ref, decided = self._track_to_fly()
                self._transfer_drag = None  # measured: no more samples
                if ref is None:
                    return await self._refuse_track(decided)
                if decided:
                    self.log(f"feasibility: {decided}")
            self._fly(phase, ref)
            self._envelope.reset()
            self._guarding = True
            if not await self._wait_reference_done():
                return self.phase
            self._guarding = False
            if self._envelope_trip is not None:
                return await self._envelope_stop()
            if self._land_requested:
                await self._operator_stop()
                if self.phase not in FLYING:
                    return self.phase
                break
        return await self._land("autopilot LAND")

    async def _land(self, why: str) -> Phase:
        self._stop_streaming()
        self._enter(Phase.LAND, why)
        await self._cmd(Phase.LAND, self.session.set_mode(Mode.LAND))
        if await self._wait_landed():
            self._enter(Phase.DONE)
        return self.phase

    async def _abort(self, where: str) -> Phase:
        """The operator's stop before lift-off (or a guard exit there): no flight."""
        if self.phase in ENDED:
            return self.phase
        self._stop_streaming()
        if self.session.status.armed:
            await self._cmd(self.phase, self.session.arm(False))
            self.log("disarmed")
        self._enter(Phase.ABORTED, f"operator stop {where}")
        return self.phase

    async def _operator_stop(self) -> None:
        """Brake to rest from the vehicle's current position and velocity, (for a return
        to launch: fly back above the launch point at that height), hover; a new stop
        request during it brakes again where the vehicle is then."""
        while True:
            home = self._launch_m if self._return_requested else None
            self._land_requested = self._return_requested = False  # a 2nd Ctrl-C holds
            state = self.session.intake.state()
            yaw = self._ref.sample(self._leg_time()).yaw_rad
            brake = Brake(state.position_m, state.velocity_m_s, self.opt.brake_accel_m_s2, yaw)
            stop = brake.stop_m
            legs: list[Trajectory] = [brake]
            speed = math.sqrt(sum(v * v for v in state.velocity_m_s))
            why = (f"operator stop: braking from {speed:.1f} m/s, hover "
                   f"{math.dist(stop, state.position_m):.1f} m ahead, then land")
            if home is not None:
                above = (home[0], home[1], stop[2])
                legs.append(Transfer(stop, above, self.opt.return_speed_m_s,
                                     self.opt.takeoff_accel_m_s2, yaw))
                why = (f"return to launch: braking from {speed:.1f} m/s, then "
                       f"{math.dist(stop, above):.1f} m back above the launch point, land")
                stop = above
            hold = Chain([*legs, Hover(stop, self.opt.hover_s, yaw)])
            self._fly(Phase.HOVER, hold, why)
            if not await self._wait_reference_done() or not self._land_requested:
                return

    async def _envelope_stop(self) -> Phase:
        """The envelope guard ended our legs: brake to rest from where the vehicle is, then
        the autopilot's hold (and its LAND if ``land_on_failsafe``); on ground contact its
        LAND at once. The flight ends ABORTED with the reason."""
        why = self._envelope_trip
        ground = why.startswith("ground contact")
        if not ground:
            state = self.session.intake.state()
            yaw = self._ref.sample(self._leg_time()).yaw_rad
            brake = Brake(state.position_m, state.velocity_m_s, self.opt.brake_accel_m_s2, yaw)
            self._fly(Phase.HOVER, brake, f"envelope: {why}: braking")
            if not await self._wait_reference_done():
                return self.phase  # a failsafe or yield meanwhile
        self._stop_streaming()
        land = ground or self.opt.land_on_failsafe
        hand_over = "LAND" if ground else "hold, then LAND" if land else "hold"
        # ended first, as a failsafe is: the guard must not take the hold for a pilot's
        # mode change, and nothing else runs after the hand-over
        self._enter(Phase.ABORTED, f"envelope: {why}; the autopilot's {hand_over}")
        await self._safe_hold(land, hold=not ground)
        return self.phase

    async def _guard(self) -> None:
        """The watchdog, from PRIME until the flight ends."""
        while self.phase not in ENDED:
            await self._watchdog_tick()
            await asyncio.sleep(0.01)

    async def _watched_sleep(self, duration_s: float) -> bool:
        """Sleep, polling every 10 ms; False as soon as the operator stops or the flight
        ended (the guard)."""
        deadline = self.clock() + duration_s
        while self.clock() < deadline:
            if self._land_requested or self.phase in ENDED:
                return False
            await asyncio.sleep(0.01)
        return True

    async def _cmd(self, phase: Phase, coro) -> None:
        if self.phase in ENDED:  # the flight ended while the sequence went on
            coro.close()
            raise FlightEnded(self.phase)
        try:
            await coro
        except CommandError as exc:
            await self._fail(phase, exc)

    async def _fail(self, phase: Phase, exc: CommandError) -> None:
        """A refused command ends the flight: stop streaming, hold if armed, raise."""
        self._stop_streaming()
        self._enter(Phase.FAILED, str(exc))
        if self.session.status.armed:
            await self._safe_hold()
        raise FlightError(phase, str(exc)) from None

    async def _enter_offboard(self, tries: int = 4, wait_s: float = 0.6) -> None:
        """OFFBOARD (PX4) / GUIDED (ArduPilot), retried while setpoints keep streaming:
        PX4 refuses until the stream has run > 1 s (proof of life), so a refusal is
        usually cured by streaming a little longer."""
        for attempt in range(1, tries + 1):
            if self.phase in ENDED or self._land_requested:
                return  # the caller ends the flight (FlightEnded, or the operator's stop)
            try:
                await self.session.set_mode(Mode.OFFBOARD)
                break
            except CommandError as exc:
                if attempt == tries:
                    await self._fail(Phase.OFFBOARD, exc)
                self.log(f"offboard refused ({exc}); streaming {wait_s:.1f} s more, "
                         f"try {attempt + 1}/{tries}")
                if not await self._watched_sleep(wait_s):
                    return  # (the operator's stop or the guard: the caller ends the flight)
        await self._expect_mode(Mode.OFFBOARD)

    async def _expect_mode(self, mode: Mode, timeout_s: float = 3.0) -> None:
        """Until a HEARTBEAT shows ``mode`` (the ACK can come before the next heartbeat),
        or the operator stops or the flight ends (the caller ends it)."""
        deadline = self.clock() + timeout_s
        while self.session.status.mode is not mode:
            if self._land_requested or self.phase in ENDED:
                return
            if self.clock() > deadline:
                self._streaming = False
                self._enter(Phase.FAILED, f"mode {mode.value} accepted but not shown")
                await self._safe_hold()
                raise FlightError(self.phase, f"HEARTBEAT never showed {mode.value}")
            await asyncio.sleep(0.02)

    async def _checks(self) -> None:
        s = self.session
        o = self.opt
        stream_hz = o.rate_hz
        if o.link_baud:
            budget = link_budget.plan(o.link_baud, o.rate_hz, o.min_telemetry_hz,
                                      o.link_signed)
            self.log(budget.describe())
            if budget.stream_hz is None:
                raise FlightError(Phase.CHECKS, budget.describe())
            stream_hz = budget.stream_hz
        for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                       mavlink.MAVLINK_MSG_ID_HIGHRES_IMU):
            await self._cmd(Phase.CHECKS, s.set_message_interval(msg_id, stream_hz))
        await self._cmd(Phase.CHECKS, s.set_message_interval(
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0))
        estimator = (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT  # ArduPilot
                     if s.status.flavor is Flavor.ARDUPILOT
                     else mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS)  # PX4
        for msg_id in (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                       estimator):
            try:  # health streams: used when the autopilot has them
                await s.set_message_interval(msg_id, HEALTH_RATE_HZ)
            except CommandError as exc:
                self.log(f"message {msg_id} not available ({exc}): not checked")
        if s.status.flavor is Flavor.ARDUPILOT:
            try:
                await s.set_message_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, MODE_WATCH_HZ)
            except CommandError as exc:
                self.log(f"HEARTBEAT at {MODE_WATCH_HZ:g} Hz refused ({exc}): a mode change "
                         "is seen within 1 s")
        await self._wait_ready()
        await asyncio.sleep(1.0)
        for name in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU"):
            rate = s.intake.rate_hz(name)
            if rate < o.min_telemetry_hz:
                raise FlightError(Phase.CHECKS, f"{name} arrives at {rate:.0f} Hz, needs >= "
                                  f"{o.min_telemetry_hz:.0f} Hz")
        if s.intake.state() is None or s.intake.age_s(self.clock()) > o.stale_s:
            raise FlightError(Phase.CHECKS, "no fresh position/attitude estimate")
        self._interruptible = False  # parameters are read and written: finish that first
        if self._land_requested:
            return
        try:
            self.inner_loop = await prepare_inner_loop(s, s.status.flavor, o.configure,
                                                       self.log, dry_run=o.dry_run)
            self.thrust_model = ThrustModel(self.mass_kg, self.inner_loop.hover_thrust)
        except (TimeoutError, InnerLoopError, ParamError) as exc:
            raise FlightError(Phase.CHECKS, str(exc)) from None
        except ValueError as exc:
            raise FlightError(Phase.CHECKS, f"hover thrust: {exc}") from None
        self.log(f"autopilot inner loop: {self.inner_loop.describe()}")
        shaped = any(math.isfinite(a) for a in self.inner_loop.max_accel_rad_s2[:2])
        self._late_limit_s = (o.late_limit_s if o.late_limit_s is not None
                              else late_limit_s(shaped))
        if o.limits is not None:
            problems = check_feasibility(
                self.trajectory, o.limits, self.thrust_model.max_thrust_n, self.mass_kg,
                drag_coefficient_n_s2_m2=o.drag_coefficient_n_s2_m2,
                linear_drag_n_s_m=o.linear_drag_n_s_m,
                thrust_headroom=o.thrust_headroom)
            if problems:
                raise FlightError(Phase.CHECKS, "trajectory not feasible: "
                                  + "; ".join(problems))
            self._plan_track_speed()
        if o.geofence is not None:
            breach = o.geofence.check_trajectory(self.trajectory)
            if breach is not None:
                raise FlightError(Phase.CHECKS, f"trajectory leaves the geofence at "
                                  f"t = {breach.t_s:.2f} s: {breach.reason}")
        self.controller = self.make_controller(self.thrust_model, self.inner_loop)

    # -- the track's speed against the drag: given, assumed, measured -------------------

    def _plan_track_speed(self) -> None:
        """CHECKS: the drag the track is checked against until the transfer measures it
        (given, or conservative when none was given), and what it means for the track."""
        o = self.opt
        self._thrust_env = ThrustEnvelope(self.trajectory)
        if o.drag_given:
            self._drag = DragModel(o.linear_drag_n_s_m, o.drag_coefficient_n_s2_m2, "given")
            return  # the check above passed with it: full speed
        self._drag = DragModel(0.0, assumed_drag_n_s2_m2(self.mass_kg), "assumed",
                               f"none given: conservative for a {self.mass_kg:g} kg "
                               "multirotor")
        k = self._slow_down(self._drag)
        fits = ("the track fits at full speed" if k == 1.0 else
                f"the track would be flown {k:.2f} x slower" if k is not None else
                f"the track would not fit even {o.max_slow_down:g} x slower")
        self.log(f"feasibility: {self._drag.describe()}: {fits}; re-checked with the drag "
                 "measured in the take-off transfer")

    def _slow_down(self, drag: DragModel) -> float | None:
        """The least slow-down at which the track's thrust fits with ``drag``, or None."""
        m = self.mass_kg
        available = self.opt.thrust_headroom * self.thrust_model.max_thrust_n / (m * G_M_S2)
        return self._thrust_env.least_slow_down(
            available, drag.quadratic_n_s2_m2 / m, drag.linear_n_s_m / m,
            self.opt.max_slow_down)

    def _track_to_fly(self) -> tuple[Trajectory | None, str]:
        """Before TRACK: the track re-checked with the drag measured in the take-off
        transfer (else the given or assumed one): itself, slowed, or None (refused), and
        what was decided."""
        if self._thrust_env is None:  # no [limits]: nothing checked
            return self.trajectory, ""
        given = self._drag if self._drag.source == "given" else None
        measured = self._transfer_drag.model(given) if self._transfer_drag else None
        drag = measured or self._drag
        k = self._slow_down(drag)
        self.drag_used = drag
        if k is None:
            ratio, _ = self._thrust_env.peak_ratio(self.opt.max_slow_down,
                                                   drag.quadratic_n_s2_m2 / self.mass_kg,
                                                   drag.linear_n_s_m / self.mass_kg)
            return None, (f"with the {drag.describe()} it needs a thrust-to-weight of "
                          f"{ratio:.2f} even {self.opt.max_slow_down:g} x slower")
        self.track_speed_factor = k
        if k > 1.0:
            return Slowed(self.trajectory, k), (f"track {k:.2f} x slower (same path) to fit "
                                                f"the thrust with the {drag.describe()}")
        return self.trajectory, f"track at full speed with the {drag.describe()}"

    async def _refuse_track(self, why: str) -> Phase:
        """The track does not fit the thrust: no track; the autopilot lands from here."""
        self._stop_streaming()
        self._enter(Phase.ABORTED, f"track refused: {why}; the autopilot's LAND")
        await self._safe_hold(land=True, hold=False)
        return self.phase

    async def _wait_ready(self) -> None:
        """Until the estimator is ready (``readiness.estimator_waits``), reporting what is
        awaited when it changes (and every ``startup_report_s``), and what the autopilot
        says meanwhile (its STATUSTEXTs of WARNING and worse); FlightError after
        ``startup_timeout_s``. PX4 reports its failing pre-flight checks only when they
        change or when asked: while they fail it is asked (MAV_CMD_RUN_PREARM_CHECKS) at
        every report."""
        s = self.session
        o = self.opt
        t0 = self.clock()
        shown: list[str] | None = None
        shown_at = t0
        said_at = t0  # autopilot texts from here on are still to be shown
        said: list[str] = []  # what it said since the last report
        while True:
            now = self.clock()
            waits = estimator_waits(s.status, s.intake.position_age_s(now))
            new = texts_since(s.status_texts, said_at)
            said_at = now
            for text in new:
                if text not in said:
                    self.log(f"autopilot: {text}")
                    said.append(text)
            if px4_needs_our_stream(s.status) and not self._streaming:
                self.log("PX4 is disarmed in OFFBOARD: streaming idle setpoints (zero "
                         "thrust) so that its pre-flight checks can pass")
                self._streaming = True  # _on_state sends zeros until PRIME
            if not waits:
                if shown:
                    self.log(f"estimator ready after {now - t0:.1f} s")
                return
            if now - t0 > o.startup_timeout_s:
                why = f" (the autopilot said: {'; '.join(said)})" if said else ""
                raise FlightError(Phase.CHECKS, f"autopilot not ready after "
                                  f"{o.startup_timeout_s:.0f} s: " + "; ".join(waits) + why)
            if waits != shown or now - shown_at >= o.startup_report_s:
                self.log("waiting for the autopilot: " + "; ".join(waits))
                shown, shown_at = waits, now
                said = []
                if s.status.flavor is Flavor.PX4 and s.status.system_status not in \
                        PX4_READY_STATES:
                    with contextlib.suppress(CommandError):  # the texts are the answer
                        await s.request_prearm_report()
            await asyncio.sleep(0.2)

    async def _lift_off(self) -> bool:
        """Leave the ground before the take-off reference starts (phase TAKEOFF, "lift-off").

        A position reference that starts climbing while the motors are still off winds the
        loop up: ArduPilot keeps its motors stopped for 2 s after arming (ARMING_DELAY_SEC,
        measured on ArduCopter SITL: motor outputs at 1000 us for 2.0 s with thrust 0.5
        commanded) and both autopilots spool up; the vehicle then launches at full thrust
        with metres of error. So, like PX4's own take-off ramp (MPC_TKO_RAMP_T), the law is
        level with the thrust ramped to ``liftoff_thrust_factor`` x hover until the vehicle
        has risen ``liftoff_height_m`` or climbs at ``liftoff_speed_m_s``; the controller
        then starts from where the vehicle is. False when a failsafe or yield ended it."""
        s = self.session
        o = self.opt
        self._launch_m = s.intake.state().position_m
        z0 = self._launch_m[2]
        self._enter(Phase.TAKEOFF, "lift-off: level, thrust ramp")
        self._liftoff_t0 = self.clock()
        while True:
            if self.phase not in FLYING:
                return False
            state = s.intake.state()
            if z0 - state.position_m[2] >= o.liftoff_height_m \
                    or -state.velocity_m_s[2] >= o.liftoff_speed_m_s:
                break
            if self._land_requested:
                self._liftoff_t0 = None
                return True  # run() hands the landing to the autopilot
            if self.clock() - self._liftoff_t0 > o.liftoff_timeout_s:
                self._liftoff_t0 = None
                await self._failsafe(f"no lift-off within {o.liftoff_timeout_s:.0f} s", land=True)
                return False
            await asyncio.sleep(0.01)
        self._liftoff_t0 = None
        self.log(f"airborne ({z0 - state.position_m[2]:.2f} m up, climbing "
                 f"{-state.velocity_m_s[2]:.2f} m/s)")
        return True

    def _liftoff_thrust(self) -> float:
        o = self.opt
        ramp = min(1.0, (self.clock() - self._liftoff_t0) / o.liftoff_ramp_s)
        return ramp * o.liftoff_thrust_factor * self.thrust_model.hover_thrust

    def _leg_time(self) -> float:
        """Where the current leg is now (s since it began, on the vehicle's clock)."""
        return self.session.intake.vehicle_now_s(self.clock()) - self._ref_t0

    def _ramp_time(self) -> float:
        """Where a pause or continue ramp begins: the leg time of the last sample the loop
        saw (s, vehicle's clock). Every later sample is newer, so the reference goes on
        from what was flown without a step; the mapped "now" runs a few ms ahead of the
        samples, and samples older than a ramp's start see its start (the reference jumped
        3.4 ms of path, 1.3 cm at 4 m/s, in one CI run)."""
        if self._last_tick_t is None:
            return self._leg_time()
        return max(self._last_tick_t - self._ref_t0, 0.0)

    def _fly(self, phase: Phase, ref: Trajectory, why: str = "",
             from_tau_s: float | None = None) -> None:
        """Fly ``ref`` from now as ``phase``; ``from_tau_s``: from that time of its own, at
        rest there, up to speed along its path (a track resumed)."""
        if phase in (Phase.TAKEOFF, Phase.TRANSFER):
            self.controller.reset()
        self._ref = Retimed(ref, self.opt.brake_accel_m_s2)  # a ground station may pause it
        if from_tau_s:
            self._ref.start_at_rest(from_tau_s)
        self._ref_t0 = self.session.intake.vehicle_now_s(self.clock())
        if phase is self.phase and not why:  # TAKEOFF after its lift-off: it goes on
            self.log(f"[{self.clock():10.3f}] {phase.value} reference {ref.duration_s:.1f} s")
        else:
            self._enter(phase, why or f"{ref.duration_s:.1f} s")

    async def _wait_reference_done(self) -> bool:
        """Until the reference has played out (paused, it waits) or the operator stops it
        (True); False if a failsafe/yield ended the flight."""
        next_status = self.clock() + self.opt.status_period_s
        updates_at_status = self.stats.updates
        while not self._ref.done(self._leg_time()):
            if self.phase not in FLYING:
                return False
            if self._land_requested or (self._guarding and self._envelope_trip is not None):
                return True
            now = self.clock()
            if self.opt.status_period_s > 0 and now >= next_status:
                rate = (self.stats.updates - updates_at_status) / self.opt.status_period_s
                updates_at_status = self.stats.updates
                next_status += self.opt.status_period_s
                self.log(self.status_line(rate))
            await asyncio.sleep(0.01)
        return self.phase in FLYING

    def status_line(self, loop_rate_hz: float) -> str:
        """Phase, tracking error and achieved loop rate, for the operator."""
        state = self.session.intake.state()
        err = math.nan
        if state is not None and self._ref is not None:
            ref = self._ref.sample(self._leg_time())
            err = math.dist(ref.position_m, state.position_m)
        return (f"{self.phase.value:8s} t={self._leg_time():6.1f} s  "
                f"error {err:5.2f} m  loop {loop_rate_hz:5.1f} Hz")

    async def _watchdog_tick(self) -> None:
        s = self.session
        now = self.clock()
        if self.phase in FLYING:
            mode = s.status.mode
            if mode is Mode.OFFBOARD:
                self._ours_seen_s = s.status.last_heartbeat_s
            elif self.phase is not Phase.OFFBOARD:
                self._unscore_since(self._ours_seen_s)
                name = mode.value if mode else f"custom mode {s.status.custom_mode}"
                if self._pilot_leg and self.phase in PILOT_LEGS:
                    self._pilot_took_over(name)
                    return
                self._stop_streaming()
                self._enter(Phase.YIELDED, f"mode changed to {name} by someone else")
                return
        age = s.intake.age_s(now)
        imu_age = s.intake.imu_age_s(now)
        if (age > self.opt.stale_s or imu_age > self.opt.imu_stale_s) and s.drain():
            # This process was paused (a busy computer): what arrived meanwhile is still
            # in the socket, unread. Judged after it is delivered, not before.
            now = self.clock()
            age = s.intake.age_s(now)
            imu_age = s.intake.imu_age_s(now)
        if self.phase is Phase.ENGAGE:
            return  # the pilot flies: nothing to hold; the stream follows the telemetry
        if self.phase is Phase.LAND:
            # The autopilot lands on its own and nothing is streamed: a telemetry gap here
            # must not command HOLD over its LAND (_wait_landed bounds the wait).
            if age > self.opt.stale_s and not self._land_gap_logged:
                self._land_gap_logged = True
                self.log(f"telemetry stale ({age * 1e3:.0f} ms) during the autopilot's "
                         "landing: waiting for it to disarm")
            return
        if age > self.opt.stale_s:
            await self._failsafe(f"telemetry stale ({age * 1e3:.0f} ms)")
        elif imu_age > self.opt.imu_stale_s:
            await self._failsafe(f"IMU stale ({imu_age * 1e3:.0f} ms): the tracking law's "
                                 "acceleration feedback would run on an old sample")
        elif now - self._last_send_s > self.opt.stale_s and self._streaming:
            await self._failsafe(f"control loop stalled ({(now - self._last_send_s) * 1e3:.0f} ms)")

    def _check_stream_alive(self, phase: Phase) -> None:
        if self.clock() - self._last_send_s > self.opt.stale_s:
            self._streaming = False
            raise FlightError(phase, "no setpoints streamed: telemetry not arriving")

    def _stop_streaming(self) -> None:
        """No more setpoints; a backend that re-sends old ones (MAVSDK) stops that too."""
        self._streaming = False
        drop = getattr(self.session, "drop_setpoint_resend", None)
        if drop is not None:
            drop()

    async def _failsafe(self, why: str, land: bool | None = None) -> None:
        if self.phase in ENDED:  # ended already: its own exit (hold, disarm) is done
            return
        self._stop_streaming()
        if self.phase is Phase.ENGAGE:  # not engaged: the pilot flies, nothing is commanded
            self._enter(Phase.FAILSAFE, f"{why}; not engaged: nothing commanded")
            return
        self._enter(Phase.FAILSAFE, why)
        if not self.session.status.armed:
            self.log("not armed: nothing to hold")
            return
        await self._safe_hold(self.opt.land_on_failsafe if land is None else land)

    async def _safe_hold(self, land: bool = False, hold: bool = True) -> None:
        """The autopilot's hold, then its LAND if ``land`` (``hold`` False: LAND only);
        a refusal is logged, not raised: the flight has ended already."""
        s = self.session
        try:
            if hold:
                await s.set_mode(Mode.HOLD)
                self.log("autopilot hold commanded")
            if land:
                await s.set_mode(Mode.LAND)
                self.log("autopilot land commanded")
        except CommandError as exc:
            self.log(f"hold/land command failed: {exc}")

    async def _wait_landed(self) -> bool:
        """Until the autopilot disarms (True), or the flight has ended meanwhile (False: the
        operator's second Ctrl-C handed it to the autopilot's hold)."""
        deadline = self.clock() + self.opt.land_timeout_s
        while self.clock() < deadline:
            if not self.session.status.armed:
                return True
            if self.phase in ENDED:
                return False
            await asyncio.sleep(0.05)
        raise FlightError(Phase.LAND, f"still armed {self.opt.land_timeout_s:.0f} s after LAND")

def trace_path(log_dir: str | Path, stamp: str) -> tuple[Path, Path]:
    d = Path(log_dir)
    return d / f"flight-{stamp}.tlog", d / f"flight-{stamp}.csv"
