"""What the anchor tools share: an autopilot's own position controller flown along a
mission profile's trajectory and scored exactly as ``offboard fly`` scores the companion.

``tools/ardupilot_anchor.py`` (ArduPilot GUIDED) and ``tools/px4_anchor.py`` (PX4
OFFBOARD) each describe their autopilot in an :class:`AutopilotAnchor`: the parameters
that bound its position controller and the values they are raised to, the type_mask of
its SET_POSITION_TARGET_LOCAL_NED, its take-off, and optional diagnostics. :func:`fly`
does the rest the same way for both:

1. connect with the project's MAVLink stack (``offboard.mavlink``, ``VehicleSession``),
   lock the link to the autopilot once its HEARTBEAT identified it, ask for telemetry at
   ``offboard fly``'s rates (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU at
   250 Hz) and wait for it as ``offboard fly`` does (``readiness.estimator_waits``);
2. raise the limits (only those not already at their value are written, in the
   anchor's order; each one written is recorded as it is written);
3. the anchor's take-off to the start altitude above the launch point, then a smooth
   rest-to-rest transfer to the trajectory's start (``offboard fly``'s take-off speed and
   acceleration), held until the vehicle is there and at rest;
4. TRACK: position + velocity + acceleration (+ heading) targets along the reference,
   streamed at 50 Hz on monotonic deadlines; every new vehicle state (each attitude
   sample, pose carried to its time: ``TelemetryIntake``) is paired with the reference
   sampled at the state's own time, mapped onto our clock, as ``FlightManager`` does;
5. the autopilot's LAND, until it disarms;
6. every parameter written is restored (last first), also when the flight failed, was
   stopped (Ctrl-C: the autopilot lands first) or the task was cancelled.

The summary has ``offboard fly``'s keys for the track (``md_m``, ``rmse_m``,
``response_time_s``, ``max_error_m``, ``result``, ``params_changed``) plus the lag along
and the offset across the direction of travel, and the anchor's diagnostics.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard import metrics
from offboard.companion.flight import FlightOptions
from offboard.companion.inner_loop import ParamChange, restore_params
from offboard.companion.readiness import PX4_READY_STATES, estimator_waits
from offboard.companion.vehicle import CommandError, ParamError, VehicleSession, texts_since
from offboard.config.profile import Profile, load_profile
from offboard.mavlink import make_link
from offboard.mavlink.dialect import Flavor, Mode
from offboard.mavlink.tlog import TlogWriter
from offboard.trajectory import Hover, Trajectory
from offboard.trajectory.transfer import Transfer
from offboard.types import Reference, Vec3, VehicleState

STREAM_HZ = 50.0
"""Position targets per second: what a user of the autopilot alone would stream."""
TELEMETRY_HZ = FlightOptions().rate_hz
"""LOCAL_POSITION_NED / ATTITUDE_QUATERNION / HIGHRES_IMU rate asked for: ``offboard
fly``'s default ``--rate-hz``, so the track is sampled as the companion's is."""
HEALTH_HZ = 2.0
MSG = {"SYS_STATUS": 1, "GPS_RAW_INT": 24, "ATTITUDE_QUATERNION": 31,
       "LOCAL_POSITION_NED": 32, "HIGHRES_IMU": 105, "EKF_STATUS_REPORT": 193,
       "ESTIMATOR_STATUS": 230, "EXTENDED_SYS_STATE": 245}
ESTIMATOR_MSG = {Flavor.ARDUPILOT: MSG["EKF_STATUS_REPORT"], Flavor.PX4: MSG["ESTIMATOR_STATUS"]}
MAV_FRAME_LOCAL_NED = 1
# POSITION_TARGET_TYPEMASK (common.xml): a set bit means "ignore this field".
IGNORE_POSITION = 0x007  # X 1, Y 2, Z 4
IGNORE_VELOCITY = 0x038  # VX 8, VY 16, VZ 32
IGNORE_ACCELERATION = 0x1C0  # AX 64, AY 128, AZ 256
FORCE_SET = 0x200  # the acceleration fields are a force (neither autopilot supports it)
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
MAV_PARAM_TYPE_REAL32 = 9
MAV_PARAM_TYPE_REAL64 = 10

POLL_S = 0.02
TAKEOFF_SPEED_M_S = FlightOptions().takeoff_speed_m_s  # offboard fly's take-off legs
TAKEOFF_ACCEL_M_S2 = FlightOptions().takeoff_accel_m_s2
START_TOLERANCE_M = 0.5  # at the start before TRACK: within this ...
START_REST_M_S = 0.5  # ... and slower than this. PX4 SITL hovering on a fixed OFFBOARD
# target wanders 0.3-0.6 m (mean) at 0.3-0.4 m/s: measured, 0-7 % of its samples were
# within 0.2 m and 0.2 m/s (two flights in eight never got there in 30 s), 23-89 %
# within 0.5 m and 0.5 m/s. Both are small against the anchors' metres of error.
START_HOLD_S = 1.0  # the start held at least this long (offboard fly: 1 s hover)
START_TIMEOUT_S = 30.0
LAND_TIMEOUT_S = 120.0
READY_TIMEOUT_S = 180.0
HOLD_FOREVER_S = 1e6
CLOCK_RATE_TOLERANCE = 0.03
"""How far the autopilot's clock may run from real time during TRACK without a warning.
PX4 SITL's runs about 1.5 % slow when the host has room; on a loaded host (load 7 on
2 cores, measured) its SIH world ran at 0.65-0.81 x real time, so the reference, streamed
on the host's clock, was 1.2-1.5 x faster for the vehicle and the errors up to twice as
large: such a flight does not compare with one at real time."""
MOVING_M_S = 0.5  # the lag/cross-track split uses reference speeds above this
CRUISE_FRACTION = 0.95  # reference speed at least this x its peak: "at cruise"


def position_target_mask(acceleration: bool = True, yaw: bool = True) -> int:
    """SET_POSITION_TARGET_LOCAL_NED type_mask: position and velocity always used, the
    acceleration (feed-forward) with ``acceleration``, heading and yaw rate with ``yaw``."""
    mask = 0
    if not acceleration:
        mask |= IGNORE_ACCELERATION
    if not yaw:
        mask |= IGNORE_YAW | IGNORE_YAW_RATE
    return mask


@dataclass(frozen=True)
class ParamTarget:
    """A parameter set to ``value`` for the flight (its type is the autopilot's own, as
    its PARAM_VALUE reports it)."""

    name: str
    value: float


def param_writes(targets: Sequence[ParamTarget], current: Mapping[str, float],
                 integer: Mapping[str, bool] | None = None) -> list[ParamChange]:
    """The writes that bring every target to its value, in the targets' order (an
    autopilot may clamp one parameter to another when it reads them, PX4 MPC_XY_CRUISE to
    MPC_XY_VEL_MAX: the bound comes first; restoring goes last first). A parameter
    already at its value is not written, so there is nothing to restore for it; one
    named twice (``--param`` over an anchor's limit) is written once, the later value."""
    integer = integer or {}
    value = {t.name: t.value for t in targets}  # a name given twice: the later value wins
    out = []
    for name in dict.fromkeys(t.name for t in targets):  # at its first place
        old = current[name]
        if not math.isclose(old, value[name], rel_tol=1e-6, abs_tol=1e-6):
            out.append(ParamChange(name, old, value[name], integer.get(name, False)))
    return out


def parse_param_overrides(items: Iterable[str]) -> tuple[ParamTarget, ...]:
    """``NAME=VALUE`` strings (``--param``) as targets."""
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            out.append(ParamTarget(name.strip().upper(), float(value)))
        except ValueError:
            raise ValueError(f"--param {item!r}: give NAME=VALUE, e.g. MPC_XY_VEL_I_ACC=2"
                             ) from None
    return tuple(out)


def load_anchor_profile(path: str, ramp_s: float | None = None) -> Profile:
    """The mission profile, its trajectory's speed ramps set to ``ramp_s`` [s] when given
    (validated with the rest of the profile: trajectories without ``ramp_s`` refuse)."""
    return load_profile(path, None if ramp_s is None else {"trajectory.ramp_s": ramp_s})


# -- scoring -------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class TrackRow:
    """One vehicle state of TRACK and the reference at the state's own time."""

    t_s: float  # reference time [s] since the track started
    ref_position_m: Vec3
    ref_velocity_m_s: Vec3
    position_m: Vec3


def track_row(trajectory: Trajectory, t0_s: float, state: VehicleState) -> TrackRow:
    """``state`` against ``trajectory`` started at local time ``t0_s``: the reference is
    sampled at the sample's own (mapped) time, not at its arrival (``FlightManager``)."""
    ref = trajectory.sample(state.t_s - t0_s)
    return TrackRow(ref.t_s, ref.position_m, ref.velocity_m_s, state.position_m)


def clock_check(first: tuple[float, float] | None, last: tuple[float, float] | None
                ) -> dict[str, Any]:
    """The autopilot's clock rate over TRACK from its stamps against their arrival
    (``(remote_s, local_s)`` of the first and last sample; 1 = real time), with a
    warning beyond CLOCK_RATE_TOLERANCE."""
    if first is None or last is None or last[1] - first[1] < 1.0:
        return {}
    rate = (last[0] - first[0]) / (last[1] - first[1])
    out: dict[str, Any] = {"autopilot_clock_rate": rate}
    if abs(rate - 1.0) > CLOCK_RATE_TOLERANCE:
        out["warning"] = (f"the autopilot's clock ran at {rate:.3f} x real time during TRACK: "
                          f"the reference, streamed in real time, was {1.0 / rate:.2f} x as "
                          "fast for the vehicle (a loaded SITL host?); the figures do not "
                          "compare with a flight at real time")
    return out


def tracking_summary(rows: Sequence[TrackRow], tolerance_m: float, hold_s: float) -> dict:
    """``offboard fly``'s track figures (``FlightManager.tracking_summary``: MD, RMSE,
    response time, the largest distance), plus ``lag_m`` (mean error against the
    direction of travel: positive = behind) and ``cross_track_m`` (mean horizontal error
    to the right of it: on a counter-clockwise circle, outwards), over the rows where
    the reference moves faster than MOVING_M_S; ``cruise_rmse_m`` is the RMSE where it
    moves at CRUISE_FRACTION of its peak speed or more (the same stretch whatever the
    ramps: comparable between ramp lengths, which the whole-track RMSE is not)."""
    if len(rows) < 2:
        return {}
    t = np.array([r.t_s for r in rows])
    ref = np.array([r.ref_position_m for r in rows])
    pos = np.array([r.position_m for r in rows])
    sc = metrics.tracking_score(t, ref, pos, tolerance_m, hold_s)
    out = {"md_m": dict(zip("xyz", sc.md_m, strict=True)),
           "rmse_m": dict(zip("xyz", sc.rmse_m, strict=True)),
           "response_time_s": {"x": sc.response_time_s[0], "y": sc.response_time_s[1]},
           "max_error_m": float(np.max(np.linalg.norm(pos - ref, axis=1))),
           "samples": len(rows)}
    vel = np.array([r.ref_velocity_m_s for r in rows])[:, :2]
    speed = np.linalg.norm(vel, axis=1)
    cruise = (speed >= CRUISE_FRACTION * speed.max()) & (speed > MOVING_M_S)
    if np.any(cruise):
        out["cruise_rmse_m"] = dict(zip("xyz", metrics.rmse((pos - ref)[cruise]), strict=True))
    moving = speed > MOVING_M_S
    if np.any(moving):
        along = vel[moving] / speed[moving, None]
        right = np.stack([-along[:, 1], along[:, 0]], axis=1)  # NED: (x, y) -> (-y, x)
        err = (pos - ref)[moving, :2]
        out["lag_m"] = float(-np.mean(np.sum(err * along, axis=1)))
        out["cross_track_m"] = float(np.mean(np.sum(err * right, axis=1)))
    return out


# -- the flight ----------------------------------------------------------------------------

class AnchorError(RuntimeError):
    """The anchor flight could not go on."""


class Stopped(Exception):
    """The operator stopped the flight (Ctrl-C)."""


class Yielded(Exception):
    """Someone else changed the mode: the anchor stops streaming and leaves the vehicle."""


class Diagnostics(Protocol):
    """What an anchor records of its autopilot's controller during TRACK."""

    async def prepare(self, flight: Flight) -> None: ...
    def on_message(self, msg, t_local_s: float) -> None: ...
    def summary(self, trajectory: Trajectory, t0_s: float) -> dict: ...


@dataclass(frozen=True)
class AutopilotAnchor:
    """One autopilot's position controller as an anchor.

    controller: the summary's name for it.
    limits: parameters raised for the flight, in write order.
    yaw: the targets carry the reference heading and yaw rate (else they are ignored).
    take_off: coroutine ``(flight, climb_m, yaw_rad)`` that leaves the vehicle airborne
        near ``climb_m`` (the start altitude above the launch point; ``yaw_rad`` the
        trajectory's first heading) in ``Mode.OFFBOARD`` (PX4 OFFBOARD / ArduPilot
        GUIDED), ``flight.expect_mode`` set.
    diagnostics: a factory of :class:`Diagnostics`, or None.
    rest_mode: the mode a disarmed vehicle is left in after the flight, and switched to
        before it when found disarmed in ``Mode.OFFBOARD`` (PX4: see px4_anchor), or None.
    """

    controller: str
    limits: tuple[ParamTarget, ...]
    yaw: bool
    take_off: Callable[[Flight, Vec3, float], Awaitable[None]]
    diagnostics: Callable[[], Diagnostics] | None = None
    rest_mode: Mode | None = None


class Flight:
    """The live flight: the session, the streamed reference, the checks, the records."""

    def __init__(self, session: VehicleSession, stop: asyncio.Event,
                 log: Callable[[str], None] = print) -> None:
        self.session = session
        self.stop = stop
        self.log = log
        self.type_mask = 0
        self.expect_mode: Mode | None = None  # once entered: another mode = taken over
        self.airborne = False  # armed for the flight: a disarm means it ended
        self.armed_by_us = False  # an ARM was accepted: land before leaving it
        self.param_types: dict[str, int] = {}  # PARAM_VALUE param_type by name
        self.rows: list[TrackRow] = []
        self.track_t0_s: float | None = None
        self.diagnostics: Diagnostics | None = None
        self.targets_sent = 0
        self._traj: Trajectory | None = None
        self._t0 = 0.0
        self._recording = False
        self._stream_task: asyncio.Task | None = None
        self._boot_s = time.monotonic()
        self.clock_first: tuple[float, float] | None = None  # TRACK: (remote, arrival) [s]
        self.clock_last: tuple[float, float] | None = None

    # -- what comes in

    def on_message(self, msg, rx_s: float) -> None:
        kind = msg.get_type()
        if kind == "PARAM_VALUE":
            pid = msg.param_id
            pid = (pid.decode(errors="replace") if isinstance(pid, bytes) else pid)
            self.param_types[pid.rstrip("\x00")] = msg.param_type
            return
        if not self._recording:
            return
        if kind == "ATTITUDE_QUATERNION":
            self.clock_last = (msg.time_boot_ms * 1e-3, rx_s)
            if self.clock_first is None:
                self.clock_first = self.clock_last
        if self.diagnostics is not None:
            stamp = getattr(msg, "time_boot_ms", None)
            if stamp is not None and self.session.intake.clock.offset_s is not None:
                self.diagnostics.on_message(msg, self.session.intake.clock.to_local(
                    stamp * 1e-3))

    def on_state(self, state: VehicleState, _rx_s: float) -> None:
        if self._recording and self._traj is not None:
            self.rows.append(track_row(self._traj, self._t0, state))

    def state(self) -> VehicleState:
        state = self.session.intake.state()
        if state is None:
            raise AnchorError("no vehicle state (LOCAL_POSITION_NED / ATTITUDE_QUATERNION)")
        return state

    # -- the stream

    def send_target(self, ref: Reference) -> None:
        sys_id, comp_id = self.session.target
        ms = int((time.monotonic() - self._boot_s) * 1e3) & 0xFFFFFFFF
        self.session.send(self.session.mav.set_position_target_local_ned_encode(
            ms, sys_id, comp_id, MAV_FRAME_LOCAL_NED, self.type_mask, *ref.position_m,
            *ref.velocity_m_s, *ref.acceleration_m_s2, ref.yaw_rad, ref.yaw_rate_rad_s))
        self.targets_sent += 1

    async def _stream(self) -> None:
        period = 1.0 / STREAM_HZ
        deadline = time.monotonic()
        while True:
            now = time.monotonic()
            if self._traj is not None:
                self.send_target(self._traj.sample(now - self._t0))
            deadline += period
            if deadline < now:  # fell behind (a stall): resume the schedule from now
                deadline = now + period
            await asyncio.sleep(deadline - time.monotonic())

    def follow(self, trajectory: Trajectory, record: bool = False) -> None:
        """Stream ``trajectory`` from now (starting the stream if needed); with ``record``
        every new vehicle state is scored against it (TRACK)."""
        self._traj, self._t0 = trajectory, time.monotonic()
        self._recording = record
        if record:
            self.track_t0_s = self._t0
        if self._stream_task is None:
            self._stream_task = asyncio.get_running_loop().create_task(self._stream())

    def stop_streaming(self) -> None:
        self._recording = False
        self._traj = None
        if self._stream_task is not None:
            self._stream_task.cancel()
            self._stream_task = None

    # -- waiting

    def check(self) -> None:
        """Raise when the flight must not go on: stop asked, mode taken over, disarmed."""
        st = self.session.status
        if self.stop.is_set():
            raise Stopped()
        if self.expect_mode is not None and st.mode is not self.expect_mode:
            name = st.mode.value if st.mode is not None else f"custom_mode {st.custom_mode}"
            raise Yielded(f"mode changed to {name} by someone else")
        if self.airborne and not st.armed:
            raise AnchorError("the vehicle disarmed in flight")

    async def wait(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            self.check()
            if time.monotonic() > deadline:
                raise AnchorError(f"{what}: not within {timeout_s:.0f} s")
            await asyncio.sleep(POLL_S)

    async def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` (the stream goes on), checking as :meth:`wait` does."""
        end = time.monotonic() + duration_s
        await self.wait(lambda: time.monotonic() >= end, duration_s + 1.0, "sleep")

    async def fly_leg(self, trajectory: Trajectory, record: bool = False) -> None:
        """Stream ``trajectory`` to its end."""
        self.follow(trajectory, record)
        await self.wait(lambda: time.monotonic() - self._t0 >= trajectory.duration_s,
                        trajectory.duration_s + 5.0, "trajectory")

    async def settle_at(self, point: Vec3, yaw_rad: float, tol_m: float,
                        timeout_s: float = START_TIMEOUT_S, what: str = "") -> None:
        """Hold ``point`` at least START_HOLD_S, then until the vehicle is within
        ``tol_m`` of it and slower than START_REST_M_S."""
        self.follow(Hover(point, HOLD_FOREVER_S, yaw_rad))
        t0 = time.monotonic()

        def there() -> bool:
            st = self.state()
            return (time.monotonic() - t0 >= START_HOLD_S
                    and math.dist(st.position_m, point) <= tol_m
                    and math.hypot(*st.velocity_m_s) <= START_REST_M_S)

        await self.wait(there, timeout_s, what or f"reach {tuple(round(c, 2) for c in point)}")

    async def enter_mode(self, mode: Mode, tries: int = 4, retry_s: float = 0.6) -> None:
        """Switch to ``mode`` (re-asked while refused: PX4 wants the stream first), until
        HEARTBEAT shows it; from then on a change by anyone else ends the flight."""
        for attempt in range(1, tries + 1):
            try:
                await self.session.set_mode(mode)
                break
            except CommandError as exc:
                if attempt == tries:
                    raise
                self.log(f"{mode.value} refused ({exc}); again in {retry_s:.1f} s")
                await asyncio.sleep(retry_s)
        await self.wait(lambda: self.session.status.mode is mode, 3.0,
                        f"HEARTBEAT showing {mode.value}")
        self.expect_mode = mode

    async def arm(self) -> None:
        await self.session.arm(True)
        self.armed_by_us = True
        await self.wait(lambda: self.session.status.armed, 3.0, "HEARTBEAT showing armed")
        self.airborne = True

    async def land(self) -> None:
        """The autopilot's LAND (the stream runs until it is accepted), until disarmed."""
        self.expect_mode = None
        if self.session.status.mode is not Mode.LAND:
            await self.session.set_mode(Mode.LAND)
        self.stop_streaming()
        self.airborne = False
        deadline = time.monotonic() + LAND_TIMEOUT_S
        while self.session.status.armed:
            if time.monotonic() > deadline:
                raise AnchorError(f"still armed {LAND_TIMEOUT_S:.0f} s after LAND")
            await asyncio.sleep(0.1)

    # -- parameters

    async def read_param(self, name: str) -> tuple[float, bool]:
        """Value and integer-ness (the autopilot's PARAM_VALUE type) of ``name``."""
        value = await self.session.read_param(name)
        ptype = self.param_types.get(name, MAV_PARAM_TYPE_REAL32)
        return value, ptype not in (MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_REAL64)

    async def set_params(self, targets: Sequence[ParamTarget],
                         changes: list[ParamChange]) -> None:
        """Write ``targets``; each write is appended to ``changes`` as soon as it is done."""
        current, integer = {}, {}
        for t in targets:
            current[t.name], integer[t.name] = await self.read_param(t.name)
        for c in param_writes(targets, current, integer):
            got = await self.session.write_param(c.name, c.new, c.integer)
            changes.append(ParamChange(c.name, c.old, got, c.integer))
            self.log(f"parameter {c.name} {c.old:g} -> {got:g}")


async def request_streams(s: VehicleSession, streams: Mapping[int, float],
                          log: Callable[[str], None]) -> None:
    for msg_id, hz in streams.items():
        try:
            await s.set_message_interval(msg_id, hz)
        except CommandError as exc:
            log(f"message {msg_id} not available at {hz:g} Hz ({exc})")


async def wait_ready(f: Flight, timeout_s: float = READY_TIMEOUT_S) -> None:
    """Telemetry at ``offboard fly``'s rates, then until ``estimator_waits`` is empty (PX4
    is asked for the reasons of failing pre-flight checks, MAV_CMD_RUN_PREARM_CHECKS)."""
    s = f.session
    for name in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU"):
        await s.set_message_interval(MSG[name], TELEMETRY_HZ)
    await request_streams(s, {MSG["EXTENDED_SYS_STATE"]: 5.0, MSG["SYS_STATUS"]: HEALTH_HZ,
                              MSG["GPS_RAW_INT"]: HEALTH_HZ,
                              ESTIMATOR_MSG[s.status.flavor]: HEALTH_HZ}, f.log)
    t0 = time.monotonic()
    shown: list[str] = []
    while waits := estimator_waits(s.status, s.intake.position_age_s(time.monotonic())):
        f.check()
        if time.monotonic() - t0 > timeout_s:
            said = texts_since(s.status_texts, t0)
            raise AnchorError(f"autopilot not ready after {timeout_s:.0f} s: "
                              + "; ".join(waits) + (f" (it said: {'; '.join(said)})"
                                                    if said else ""))
        if waits != shown:
            f.log("waiting for the autopilot: " + "; ".join(waits))
            shown = waits
            if s.status.flavor is Flavor.PX4 and s.status.system_status not in \
                    PX4_READY_STATES:
                with contextlib.suppress(CommandError):
                    await s.request_prearm_report()
        await asyncio.sleep(0.2)
    f.log(f"autopilot ready after {time.monotonic() - t0:.1f} s")


async def fly(url: str, profile: Profile, anchors: Mapping[Flavor, AutopilotAnchor],
              accel: bool = True, extra_params: Sequence[ParamTarget] = (),
              stop: asyncio.Event | None = None, log_dir: str | None = None,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """Fly ``profile``'s trajectory with the autopilot's own position controller (the
    anchor of ``anchors`` for the flavour its HEARTBEAT names); the summary (module doc).
    ``extra_params`` are set after the anchor's limits and restored with them; ``stop``
    set: the flight stops (result ``aborted``), the autopilot lands if airborne."""
    traj = profile.trajectory
    summary: dict[str, Any] = {"profile": profile.name, "result": "failed",
                               "ramp_s": profile.trajectory_spec.get("ramp_s"),
                               "duration_s": traj.duration_s, "stream_hz": STREAM_HZ,
                               "acceleration_targets": accel}
    tlog = None
    if log_dir is not None:
        tlog = TlogWriter(Path(log_dir) / f"anchor-{time.strftime('%Y%m%d-%H%M%S')}.tlog")
        summary["tlog"] = str(tlog.path)

    def on_message(msg, peer) -> None:
        s.handle(msg, peer.last_rx_monotonic_s)  # stamped at arrival, before decoding
        if link.accepted_peer is None and s.status.flavor is not None:
            link.accept_only(peer)  # as offboard fly: only the autopilot from now on
        f.on_message(msg, peer.last_rx_monotonic_s)

    link = make_link(url, component_id=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, on_message=on_message)
    s = VehicleSession(link.send, tlog=tlog)
    f = Flight(s, stop or asyncio.Event(), log)
    s.on_state = f.on_state
    changes: list[ParamChange] = []
    taken_over = False
    anchor: AutopilotAnchor | None = None
    try:
        await link.start()
        s.start_heartbeat()
        await f.wait(lambda: s.status.flavor is not None, READY_TIMEOUT_S,
                     "an autopilot's HEARTBEAT")
        st = s.status
        anchor = anchors.get(st.flavor)
        if anchor is None:
            raise AnchorError(f"no anchor for {st.flavor.value} here (this tool flies "
                              + " / ".join(a.value for a in anchors) + ")")
        f.type_mask = position_target_mask(accel, anchor.yaw)
        summary.update(autopilot=st.flavor.value, system_id=st.system_id,
                       controller=anchor.controller, type_mask=f.type_mask)
        log(f"{st.flavor.value} (system {st.system_id}): {anchor.controller}, "
            f"type_mask {f.type_mask:#05x}")
        if anchor.rest_mode is not None and not st.armed and st.mode is Mode.OFFBOARD:
            log(f"disarmed in {st.mode.value}: switching to {anchor.rest_mode.value} first")
            await s.set_mode(anchor.rest_mode)
        await wait_ready(f)
        await f.set_params((*anchor.limits, *extra_params), changes)
        if anchor.diagnostics is not None:
            f.diagnostics = anchor.diagnostics()
            await f.diagnostics.prepare(f)
        start = traj.sample(0.0)
        ground = f.state().position_m
        climb = (ground[0], ground[1], start.position_m[2])
        log(f"take-off to {-climb[2]:.1f} m above the launch point")
        await anchor.take_off(f, climb, start.yaw_rad)
        here = f.state().position_m
        transfer = Transfer(here, start.position_m, TAKEOFF_SPEED_M_S, TAKEOFF_ACCEL_M_S2,
                            start.yaw_rad)
        log(f"transfer {math.dist(here, start.position_m):.1f} m to the start "
            f"({transfer.duration_s:.1f} s)")
        await f.fly_leg(transfer)
        await f.settle_at(start.position_m, start.yaw_rad, START_TOLERANCE_M,
                          what="reach the trajectory's start at rest")
        log(f"tracking ({traj.duration_s:.1f} s)")
        await f.fly_leg(traj, record=True)
        log("LAND")
        await f.land()
        summary["result"] = "done"
    except Stopped:
        summary["result"] = "aborted"
        log("stopped by the operator")
    except Yielded as exc:
        taken_over = True
        summary["result"] = "yielded"
        summary["error"] = str(exc)
        log(f"yielded: {exc}")
    except (AnchorError, CommandError, ParamError, TimeoutError, OSError) as exc:
        summary["error"] = f"{type(exc).__name__}: {exc}"
        log(f"failed: {summary['error']}")
    finally:
        try:
            if s.status.armed and f.armed_by_us and not taken_over:
                log("landing (the autopilot's LAND)")
                try:
                    await f.land()
                except (AnchorError, CommandError, TimeoutError, OSError) as exc:
                    log(f"LAND after the stop: {exc}")
        finally:  # also when cancelled (a second Ctrl-C) during that landing
            f.stop_streaming()
            if anchor is not None and anchor.rest_mode is not None and f.targets_sent \
                    and not s.status.armed and s.status.mode is not anchor.rest_mode:
                try:
                    await s.set_mode(anchor.rest_mode)
                    log(f"left disarmed in {anchor.rest_mode.value}")
                except (CommandError, TimeoutError, OSError) as exc:
                    log(f"could not switch to {anchor.rest_mode.value}: {exc}")
            if changes:
                failed = await restore_params(s, tuple(changes), log, s.status.flavor)
                summary["params_restored"] = not failed
                if failed:
                    summary["params_restore_errors"] = failed
            summary["params_changed"] = [{"name": c.name, "old": c.old, "new": c.new}
                                         for c in changes]
            summary["landed"] = not s.status.armed
            summary["targets_sent"] = f.targets_sent
            summary.update(tracking_summary(f.rows, profile.score.response_tolerance_m,
                                            profile.score.response_hold_s))
            summary.update(clock_check(f.clock_first, f.clock_last))
            if "warning" in summary:
                log("WARNING: " + summary["warning"])
            if f.diagnostics is not None and f.track_t0_s is not None:
                summary["diagnostics"] = f.diagnostics.summary(traj, f.track_t0_s)
            s.close()
            link.close()
            if tlog is not None:
                tlog.close()
    return summary


# -- the command line ----------------------------------------------------------------------

def argument_parser(description: str, connect_example: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--connect", required=True, help=f"e.g. {connect_example}")
    ap.add_argument("--profile", required=True)
    ap.add_argument("--ramp-s", type=float, metavar="S",
                    help="the trajectory's speed ramps [s] instead of the profile's")
    ap.add_argument("--no-accel", action="store_true",
                    help="position and velocity targets only (acceleration ignored)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="also set this parameter for the flight (restored at the end); "
                         "repeatable")
    ap.add_argument("--log-dir", metavar="DIR", help="write the flight's .tlog there")
    ap.add_argument("--json", metavar="OUT")
    return ap


def format_summary(s: Mapping[str, Any]) -> str:
    rows = [f"result: {s.get('result')}  ({s.get('profile')}, {s.get('controller')}, "
            f"ramp {s.get('ramp_s')} s)" + (f": {s['error']}" if "error" in s else "")]
    if "rmse_m" in s:
        rows.append(f"{'':4s}{'MD [m]':>10s}{'RMSE [m]':>10s}")
        rows += [f"{ax:4s}{s['md_m'][ax]:10.3f}{s['rmse_m'][ax]:10.3f}" for ax in "xyz"]
        rows.append(f"max error {s['max_error_m']:.2f} m; lag {s.get('lag_m', math.nan):.2f} "
                    f"m, cross-track {s.get('cross_track_m', math.nan):+.2f} m (+ right)")
    if "autopilot_clock_rate" in s:
        rows.append(f"autopilot clock {s['autopilot_clock_rate']:.3f} x real time during TRACK"
                    + (": WARNING, the figures do not compare" if "warning" in s else ""))
    if s.get("params_changed"):
        rows.append("parameters " + ", ".join(f"{c['name']} {c['old']:g} -> {c['new']:g}"
                                              for c in s["params_changed"])
                    + ("; restored" if s.get("params_restored") else "; NOT all restored"))
    return "\n".join(rows)


def run(coro_factory: Callable[[asyncio.Event], Awaitable[dict]], json_out: str | None) -> int:
    """Run a flight under ``asyncio.run``: the first Ctrl-C stops it (the autopilot lands,
    the parameters are restored), a second one cancels it (parameters still restored).
    Prints and writes the summary; 0 only for a completed flight."""
    async def main() -> dict:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        task = asyncio.current_task()

        def on_sigint() -> None:
            if stop.is_set():
                print("Ctrl-C again: cancelling (parameters are still restored)",
                      file=sys.stderr)
                task.cancel()
            else:
                print("Ctrl-C: stopping (the autopilot lands; again to cancel)",
                      file=sys.stderr)
                stop.set()

        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGINT, on_sigint)
        try:
            return await coro_factory(stop)
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(signal.SIGINT)

    try:
        summary = asyncio.run(main())
    except asyncio.CancelledError:
        print("cancelled", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2, default=str))
    print(format_summary(summary))
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return 0 if summary.get("result") == "done" else 1
