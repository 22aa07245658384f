"""MAVSDK backend: ``MavsdkSession``, a drop-in for ``VehicleSession`` under FlightManager.

For users who keep their MAVSDK stack (``--backend mavsdk``): the same flight manager,
controller and watchdog fly through MAVSDK 4.x (the in-process C++ library, no gRPC, no
mavsdk_server): setpoints go out with ``Offboard.set_attitude_rate`` and the state comes
from MAVSDK's telemetry streams. The pymavlink backend (``offboard.companion.vehicle``) remains the
reference; this one trades some control for compatibility, as listed below.

What FlightManager uses, and how it maps (duck typing, same names as ``VehicleSession``):

- ``wait_heartbeat`` -> ``Mavsdk.first_autopilot`` and the first flight-mode/armed
  updates; ``status.flavor`` from ``System.autopilot_type()``. ``status.mode`` comes from
  MAVSDK's ``FlightMode`` (decoded by MAVSDK from HEARTBEAT); ``status.custom_mode`` holds
  that FlightMode's name (a string, for messages), not the raw HEARTBEAT field.
- ``set_message_interval(id, hz)`` -> ``Telemetry.set_rate_*``: LOCAL_POSITION_NED (32)
  -> ``position_velocity_ned``, ATTITUDE_QUATERNION (31) -> ``attitude_quaternion`` (it
  also carries the body rates), HIGHRES_IMU (105) -> ``imu``, EXTENDED_SYS_STATE (245)
  -> ``landed_state``. Other ids raise CommandError (UNSUPPORTED).
- ``read_param``/``write_param`` -> ``Param`` (float first, int on WRONG_TYPE; MAVSDK
  handles PX4's byte-wise integer encoding itself). Failures raise TimeoutError, which
  FlightManager reports as a CHECKS failure.
- ``arm`` -> ``Action.arm/disarm``; ``set_mode``: OFFBOARD -> ``Offboard.start()`` (needs a
  setpoint already set), HOLD -> ``Action.hold()``, LAND -> ``Action.land()``, others ->
  ``Action`` equivalents where MAVSDK has one. Failures raise ``CommandError`` with the
  nearest MAV_RESULT code and MAVSDK's own result name in the message.
- ``send_rates_thrust`` -> ``Offboard.set_attitude_rate(AttitudeRate(deg/s, thrust))``
  (MAVSDK takes degrees and converts back to rad/s for SET_ATTITUDE_TARGET, type_mask 128;
  it stamps ``time_boot_ms`` with its own clock, so that argument is unused).
- ``start_heartbeat`` is a no-op: MAVSDK sends its own HEARTBEAT at 1 Hz as the
  configured component type (COMPANION_COMPUTER, component 191, here).

Telemetry, frames and time. Samples are NED (position, velocity), quaternion ``(w, x, y, z)``
body FRD -> NED (MAVSDK copies ATTITUDE_QUATERNION q1..q4), body rates FRD, and the IMU's
specific force in FRD, turned into NED kinematic acceleration ``R f_body + g e3`` as in
``offboard.companion.telemetry``. ``Quaternion.timestamp_us`` and ``Imu.timestamp_us`` carry the
autopilot's boot time and are mapped to the local monotonic clock with
``offboard.companion.telemetry.ClockMap``. ``PositionVelocityNed`` carries no timestamp, so the
position/velocity sample time is the *local receive time* (when MAVSDK handed it to
Python): position ages and ``dt`` therefore include MAVSDK's internal delay and jitter.
The MAVSDK streams are subscribed with plain callbacks on MAVSDK's callback thread, which
stamp ``rx_s`` there and hand the sample to the event loop with ``call_soon_threadsafe``
(one hop; the asyncio generators add a queue and a task switch). ``rx_s`` is thus when
MAVSDK delivered the sample, not when its datagram arrived: MAVSDK's own receive and
dispatch time is invisible to this backend and not in its e2e latency figure.

Stale setpoints. MAVSDK re-sends the last offboard setpoint at 20 Hz on its own thread
(``OffboardImpl::set_attitude_rate`` registers a ``call_every`` of ``SEND_INTERVAL_S``
and each new setpoint postpones it, MAVSDK ``src/mavsdk/plugins/offboard/offboard_impl.cpp``),
and there is no switch to turn that off (MAVSDK issue 2346). So if this companion stops
producing setpoints, the vehicle keeps receiving the last one, and PX4's offboard-loss
failsafe (COM_OF_LOSS_T) never triggers: a risk the pymavlink backend does not have (it
sends only fresh setpoints, so silence *is* the failsafe signal). This backend cannot
prevent it, only shorten it:

- a guard *thread* (not an asyncio task, so it still runs if the event loop is blocked
  by Python code) drops MAVSDK's re-send timer when no fresh setpoint came for
  ``resend_guard_s`` (default 30 ms, inside MAVSDK's 50 ms re-send interval, so
  normally no stale setpoint leaves at all). It drops it by destroying the Offboard
  plugin instance (its ``deinit`` calls ``stop_sending_setpoints``) -- no MAVLink, no mode
  change, so a pilot who took over (YIELDED) is not overridden; the next fresh setpoint
  creates a new instance;
- ``set_mode(HOLD/LAND)`` (failsafe, landing) and ``close()`` drop it first, at once;
- MAVSDK itself stops re-sending > 3 s after ``start()`` once PX4's HEARTBEAT no longer
  shows OFFBOARD.
What remains: a frozen process (or one whose GIL is held by C code) leaves MAVSDK's C++
thread re-sending the last setpoint for as long as the process lives.

Limitations: no ``.tlog`` (MAVSDK does not hand this backend the raw traffic); ArduPilot
support is MAVSDK's (partial: flight-mode decoding and offboard/GUIDED mapping depend on
the MAVSDK version) -- tested here against the PX4 flavour only.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.telemetry import StreamStats, TelemetryIntake
from offboard.companion.vehicle import STATUS_TEXTS_KEPT, AutopilotStatus, CommandError, StatusText
from offboard.control.rotation import q_normalize
from offboard.mavlink.dialect import Flavor, Mode, set_mode_params
from offboard.types import Vec3, VehicleState

# Stream names as offboard.companion.telemetry tracks them: the MAVLink messages MAVSDK decodes.
POSE = "LOCAL_POSITION_NED"
ATTITUDE = "ATTITUDE_QUATERNION"
IMU = "HIGHRES_IMU"
# MAVSDK's StatusTextType names -> MAV_SEVERITY.
_SEVERITY = {name: getattr(mavlink, f"MAV_SEVERITY_{name}") for name in (
    "EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")}
# MAV_RESULT codes (offboard.companion.vehicle.MAV_RESULT_NAMES) nearest to MAVSDK's result names.
_RESULT_CODES = {"BUSY": mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                 "COMMAND_DENIED": mavlink.MAV_RESULT_DENIED,
                 "COMMAND_DENIED_LANDED_STATE_UNKNOWN": mavlink.MAV_RESULT_DENIED,
                 "COMMAND_DENIED_NOT_LANDED": mavlink.MAV_RESULT_DENIED,
                 "NO_SETPOINT_SET": mavlink.MAV_RESULT_DENIED,
                 "UNSUPPORTED": mavlink.MAV_RESULT_UNSUPPORTED,
                 "TIMEOUT": None, "NO_SYSTEM": None, "CONNECTION_ERROR": None}


def _command_error(command: int, exc: Exception) -> CommandError:
    """CommandError for a MAVSDK error (``exc.result`` is MAVSDK's result enum)."""
    result = getattr(exc, "result", None)
    name = getattr(result, "name", str(exc))
    return CommandError(command, _RESULT_CODES.get(name, mavlink.MAV_RESULT_FAILED),
                        f"MAVSDK {name}")


class MavsdkIntake(TelemetryIntake):
    """Latest MAVSDK telemetry as ``VehicleState``s. The picture, ``state()``, ``age_s(now)``
    and ``rate_hz(name)`` are ``TelemetryIntake``'s; only the inputs (MAVSDK's types
    instead of MAVLink messages) differ."""

    def _seen(self, name: str, remote_s: float) -> None:
        self.streams.setdefault(name, StreamStats()).seen(remote_s)

    def _mapped(self, timestamp_us: int, local_s: float) -> tuple[float, float]:
        """(local, autopilot) time of a sample stamped ``timestamp_us``."""
        if not timestamp_us:  # a stream without the autopilot's stamp: receive time
            return local_s, self.vehicle_now_s(local_s)
        remote = timestamp_us * 1e-6
        self.clock.update(remote, local_s)
        return self.clock.to_local(remote), remote

    def position_velocity(self, pv, local_s: float) -> VehicleState | None:
        """``PositionVelocityNed`` (no timestamp: stamped with the receive time)."""
        p, v = pv.position, pv.velocity
        vals = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
        if not all(map(math.isfinite, vals)):
            self.rejected += 1
            return None
        remote = self.vehicle_now_s(local_s)
        self._seen(POSE, remote)
        self._p, self._v = vals[:3], vals[3:]
        self._rx_pose = local_s
        self._s_pose = remote
        return None  # the attitude stream ticks the loop (offboard.companion.telemetry)

    def attitude(self, q, local_s: float) -> VehicleState | None:
        """``Quaternion`` (w, x, y, z; body -> NED), stamped from ``timestamp_us``."""
        vals = (q.w, q.x, q.y, q.z)
        if not all(map(math.isfinite, vals)) or abs(sum(x * x for x in vals) - 1) > 0.1:
            self.rejected += 1
            return None
        t, stamp = self._mapped(q.timestamp_us, local_s)
        self._seen(ATTITUDE, stamp)
        self._q = q_normalize(vals)
        self._t_att, self._rx_att, self._s_att = t, local_s, stamp
        return self.state()

    def angular_velocity(self, w) -> None:
        """``AngularVelocityBody`` (FRD, rad/s): from the same ATTITUDE_QUATERNION."""
        vals = (w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)
        if all(map(math.isfinite, vals)):
            self._w = vals
        else:
            self.rejected += 1

    def imu(self, imu, local_s: float) -> None:
        """``Imu``: specific force in FRD (m/s^2), stamped from ``timestamp_us``."""
        a = imu.acceleration_frd
        vals = (a.forward_m_s2, a.right_m_s2, a.down_m_s2)
        if not all(map(math.isfinite, vals)):
            self.rejected += 1
            return
        _, stamp = self._mapped(imu.timestamp_us, local_s)
        self._seen(IMU, stamp)
        self._rx_imu = local_s
        self._f_body = vals


def _mode_from_flight_mode(fm) -> Mode | None:
    return {"HOLD": Mode.HOLD, "OFFBOARD": Mode.OFFBOARD, "LAND": Mode.LAND,
            "POSCTL": Mode.POSCTL, "ALTCTL": Mode.ALTCTL, "MANUAL": Mode.MANUAL,
            "MISSION": Mode.MISSION, "RETURN_TO_LAUNCH": Mode.RTL,
            "TAKEOFF": Mode.TAKEOFF}.get(fm.name)


class MavsdkSession:
    """One autopilot through MAVSDK, with ``VehicleSession``'s interface (see module doc)."""

    def __init__(self, mavsdk, clock: Callable[[], float] = time.monotonic,
                 resend_guard_s: float = 0.03, command_timeout_s: float = 5.0) -> None:
        self.mavsdk = mavsdk  # mavsdk.asyncio.Mavsdk with a connection added
        self.clock = clock
        self.resend_guard_s = resend_guard_s
        self.command_timeout_s = command_timeout_s
        self.intake = MavsdkIntake()
        self.status = AutopilotStatus()
        self.on_state: Callable[[VehicleState, float], None] | None = None
        self.status_texts: list[StatusText] = []
        self.stale_resends_dropped = 0  # times MAVSDK's re-send timer was dropped
        self.system = None
        self._raw = None  # mavsdk.system.System (the plugins' constructor argument)
        self._direct = None  # MavlinkDirect, made when first needed
        self._tel = self._action = self._param = None
        self._off = None  # mavsdk.plugins.offboard.Offboard while setpoints are set
        self._off_lock = threading.Lock()
        self._last_send_s = -math.inf
        self.drain: Callable[[], int] = lambda: 0  # set by _subscribe
        self._loop: asyncio.AbstractEventLoop | None = None
        self._guard: threading.Thread | None = None
        self._closed = threading.Event()
        self._mode_seen = asyncio.Event()

    # -- connect and receive -----------------------------------------------------------------

    async def wait_heartbeat(self, timeout_s: float) -> AutopilotStatus:
        """Until MAVSDK found an autopilot and its flight mode is known."""
        if self.system is not None:
            return self.status
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        deadline = time.monotonic() + timeout_s
        self._loop = asyncio.get_running_loop()
        system = await self.mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise TimeoutError(f"MAVSDK found no autopilot within {timeout_s:.0f} s")
        self.system = system
        self._raw = system._system  # the asyncio wrapper's plugin argument, as its plugins use
        kind = (await system.autopilot_type()).name
        self.status.flavor = {"PX4": Flavor.PX4, "ARDUPILOT": Flavor.ARDUPILOT}.get(kind)
        if self.status.flavor is None:
            raise TimeoutError(f"MAVSDK found an autopilot of type {kind}, not PX4/ArduPilot")
        self.status.system_id = await system.get_system_id()
        self.status.last_heartbeat_s = self.clock()
        # MAVSDK does not pass on HEARTBEAT system_status; first_autopilot has found a
        # running autopilot, so readiness waits on the local position (and whatever
        # health streams this backend can request: none).
        self.status.system_status = mavlink.MAV_STATE_STANDBY
        self._tel, self._action, self._param = (Telemetry(self._raw), Action(self._raw),
                                                Param(self._raw))
        self._subscribe()
        self._guard = threading.Thread(target=self._guard_loop, name="mavsdk-resend-guard",
                                       daemon=True)
        self._guard.start()
        try:
            async with asyncio.timeout(max(0.1, deadline - time.monotonic())):
                await self._mode_seen.wait()  # (not wait_for: see VehicleSession.wait_for)
        except TimeoutError:
            raise TimeoutError("MAVSDK found the autopilot but no flight mode arrived") from None
        return self.status

    def _subscribe(self) -> None:
        tel, loop, now = self._tel, self._loop, time.monotonic
        pending: collections.deque = collections.deque()  # (handler, data, rx_s)
        scheduled = threading.Event()  # a drain is queued on the event loop

        def drain() -> int:
            scheduled.clear()  # first: what arrives from now on queues another drain
            n = 0
            while pending:
                handler, data, rx_s = pending.popleft()
                handler(data, rx_s)
                n += 1
            return n

        self.drain = drain  # the watchdog's: samples relayed but not yet handled

        def relay(handler):
            # MAVSDK's callback thread: stamp here, hand over to the event loop. One
            # wake-up of the loop serves every sample that arrived meanwhile: a wake-up per
            # sample (four 250 Hz streams) cost more than MAVSDK's thread left for them
            # (measured on PX4 SITL: 73-107 Hz of setpoints and 104 ms stalls).
            def cb(data, _user_data):
                pending.append((handler, data, now()))
                if not scheduled.is_set():
                    scheduled.set()
                    with contextlib.suppress(RuntimeError):  # the loop closed under us
                        loop.call_soon_threadsafe(drain)
            return cb

        tel.subscribe_position_velocity_ned(relay(self._on_pose))
        tel.subscribe_attitude_quaternion(relay(self._on_attitude))
        tel.subscribe_attitude_angular_velocity_body(
            relay(lambda w, _rx: self.intake.angular_velocity(w)))
        tel.subscribe_imu(relay(self.intake.imu))
        tel.subscribe_flight_mode(relay(self._on_flight_mode))
        tel.subscribe_armed(relay(self._on_armed))
        tel.subscribe_landed_state(relay(self._on_landed_state))
        tel.subscribe_status_text(relay(self._on_status_text))
        tel.subscribe_home(relay(self._on_home))

    def _emit(self, state: VehicleState | None, rx_s: float) -> None:
        if state is not None and self.on_state is not None:
            self.on_state(state, rx_s)

    def _on_pose(self, pv, rx_s: float) -> None:
        self._emit(self.intake.position_velocity(pv, rx_s), rx_s)

    def _on_attitude(self, q, rx_s: float) -> None:
        self._emit(self.intake.attitude(q, rx_s), rx_s)

    def _on_flight_mode(self, fm, rx_s: float) -> None:
        self.status.mode = _mode_from_flight_mode(fm)
        self.status.custom_mode = fm.name.lower()
        self.status.last_heartbeat_s = rx_s
        self._mode_seen.set()

    def _on_armed(self, armed: bool, rx_s: float) -> None:
        self.status.armed = bool(armed)
        self.status.last_heartbeat_s = rx_s

    def _on_status_text(self, t, rx_s: float) -> None:
        severity = _SEVERITY.get(getattr(t.type, "name", ""), mavlink.MAV_SEVERITY_INFO)
        self.status_texts.append(StatusText(rx_s, severity, t.text.rstrip("\t ")))
        del self.status_texts[:-STATUS_TEXTS_KEPT]

    def _on_home(self, p, _rx_s: float) -> None:
        self.status.home = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)

    async def request_origin(self) -> None:
        """GPS_GLOBAL_ORIGIN through MAVSDK (Telemetry.get_gps_global_origin); HOME_POSITION
        arrives through the home subscription."""
        o = await self._blocking(self._tel.get_gps_global_origin)
        self.status.origin = (o.latitude_deg, o.longitude_deg, o.altitude_m)

    async def request_prearm_report(self) -> None:
        """MAVSDK has no call for MAV_CMD_RUN_PREARM_CHECKS: refused (UNSUPPORTED)."""
        raise CommandError(mavlink.MAV_CMD_RUN_PREARM_CHECKS, mavlink.MAV_RESULT_UNSUPPORTED,
                           "not available through MAVSDK")

    def _on_landed_state(self, ls, rx_s: float) -> None:
        self.status.landed_state = int(ls)
        self.status.landed_state_s = rx_s

    # -- commands ------------------------------------------------------------------------------

    async def _blocking(self, fn, *args):
        """A blocking MAVSDK call in the executor, bounded by ``command_timeout_s``."""
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(self.command_timeout_s):  # (see VehicleSession.wait_for)
            return await loop.run_in_executor(None, fn, *args)

    async def _command(self, command: int, fn, *args) -> None:
        from mavsdk.exceptions import MavsdkError

        try:
            await self._blocking(fn, *args)
        except MavsdkError as exc:
            raise _command_error(command, exc) from None
        except TimeoutError:
            raise CommandError(command, None, "MAVSDK call timed out") from None

    def start_heartbeat(self) -> None:
        """No-op: MAVSDK sends its own HEARTBEAT (as COMPANION_COMPUTER) at 1 Hz."""

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        tel = self._tel
        setter = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: tel.set_rate_position_velocity_ned,
                  mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: tel.set_rate_attitude_quaternion,
                  mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: tel.set_rate_imu,
                  mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: tel.set_rate_landed_state}.get(msg_id)
        if setter is None:
            raise CommandError(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_UNSUPPORTED,
                               f"no MAVSDK telemetry rate for message {msg_id}")
        await self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, setter, float(rate_hz))

    async def read_param(self, name: str) -> float:
        from mavsdk.plugins.param import ParamError, ParamResult

        try:
            return float(await self._blocking(self._param.get_param_float, name))
        except ParamError as exc:
            if exc.result != ParamResult.WRONG_TYPE:
                raise TimeoutError(f"parameter {name}: MAVSDK {exc.result.name}") from None
        except TimeoutError:
            raise TimeoutError(f"parameter {name}: no answer") from None
        try:
            return float(await self._blocking(self._param.get_param_int, name))
        except ParamError as exc:
            raise TimeoutError(f"parameter {name}: MAVSDK {exc.result.name}") from None

    async def write_param(self, name: str, value: float, integer: bool) -> float:
        from mavsdk.plugins.param import ParamError

        p = self._param
        try:
            if integer:
                await self._blocking(p.set_param_int, name, int(round(value)))
            else:
                await self._blocking(p.set_param_float, name, float(value))
        except ParamError as exc:
            raise TimeoutError(f"parameter {name} = {value}: MAVSDK {exc.result.name}") from None
        return await self.read_param(name)

    async def arm(self, arm: bool = True) -> None:
        a = self._action
        await self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, a.arm if arm else a.disarm)
        self.status.armed = arm  # from the ACK at once, as VehicleSession.arm

    async def set_mode(self, mode: Mode) -> None:
        if self.system is None:
            raise CommandError(mavlink.MAV_CMD_DO_SET_MODE, None, "autopilot not identified")
        if mode is Mode.OFFBOARD:
            off = self._off
            if off is None:
                raise CommandError(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED,
                                   "MAVSDK NO_SETPOINT_SET")
            await self._command(mavlink.MAV_CMD_DO_SET_MODE, off.start)
            return
        # Leaving offboard (failsafe hold, landing, ...): MAVSDK must not keep re-sending
        # the last setpoint, whatever the command's fate.
        self.drop_setpoint_resend()
        if mode is Mode.HOLD and self.status.flavor is Flavor.ARDUPILOT:
            # MAVSDK itself refuses Action.hold() for ArduCopter (ActionResult UNSUPPORTED,
            # nothing sent: seen on the plant): the mode itself (LOITER) by DO_SET_MODE
            # through MAVSDK's own command sender (MavlinkDirect.send_command: retries,
            # IN_PROGRESS, the final ACK)
            await self._set_mode_direct(mode)
            return
        a = self._action
        action = {Mode.HOLD: a.hold, Mode.LAND: a.land, Mode.RTL: a.return_to_launch,
                  Mode.TAKEOFF: a.takeoff}.get(mode)
        if action is None:
            raise CommandError(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_UNSUPPORTED,
                               f"MAVSDK has no action for {mode.value}")
        await self._command(mavlink.MAV_CMD_DO_SET_MODE, action)

    async def _set_mode_direct(self, mode: Mode) -> None:
        """MAV_CMD_DO_SET_MODE with this flavour's mode numbers (``set_mode_params``), sent
        and answered through MAVSDK's MavlinkDirect plugin; CommandError unless ACCEPTED."""
        import json

        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage

        if self._direct is None:
            self._direct = MavlinkDirect(self._raw)
        p1, p2, p3 = set_mode_params(self.status.flavor, mode)
        target = self.status.system_id
        fields = {"target_system": target, "target_component": mavlink.MAV_COMP_ID_AUTOPILOT1,
                  "command": mavlink.MAV_CMD_DO_SET_MODE, "confirmation": 0, "param1": p1,
                  "param2": p2, "param3": p3, "param4": 0, "param5": 0, "param6": 0,
                  "param7": 0}
        cmd = MavlinkMessage("COMMAND_LONG", 0, 0, target, mavlink.MAV_COMP_ID_AUTOPILOT1,
                             json.dumps(fields))
        ack = None

        def send():
            nonlocal ack
            ack = self._direct.send_command(cmd)

        await self._command(mavlink.MAV_CMD_DO_SET_MODE, send)
        result = json.loads(ack.fields_json).get("result")
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandError(mavlink.MAV_CMD_DO_SET_MODE, result,
                               f"{mode.value} (MAVLink direct)")

    # -- setpoints -------------------------------------------------------------------------------

    def send_rates_thrust(self, time_boot_ms: int, rates_rad_s: Vec3, thrust: float) -> None:
        """Body rates (rad/s, FRD) and thrust 0..1 -> ``Offboard.set_attitude_rate`` (deg/s).

        ``time_boot_ms`` is unused: MAVSDK stamps the message with its own clock. The call
        packs and sends the SET_ATTITUDE_TARGET synchronously (a few microseconds)."""
        from mavsdk.plugins.offboard import AttitudeRate, Offboard, OffboardError

        sp = AttitudeRate(math.degrees(rates_rad_s[0]), math.degrees(rates_rad_s[1]),
                          math.degrees(rates_rad_s[2]), float(thrust))
        with self._off_lock:
            if self._raw is None or self._closed.is_set():
                return
            if self._off is None:
                self._off = Offboard(self._raw)
            self._last_send_s = time.monotonic()
            try:
                self._off.set_attitude_rate(sp)
            except OffboardError:
                pass  # CONNECTION_ERROR: nothing went out; the watchdog sees the silence

    def drop_setpoint_resend(self) -> None:
        """Stop MAVSDK re-sending the last setpoint now, without any MAVLink or mode change
        (destroying the Offboard plugin runs its ``deinit`` -> ``stop_sending_setpoints``)."""
        with self._off_lock:
            off, self._off = self._off, None
        if off is not None:
            off.destroy()
            self.stale_resends_dropped += 1

    def _guard_loop(self) -> None:
        period = min(0.01, self.resend_guard_s / 3)
        while not self._closed.wait(period):
            if self._off is not None and time.monotonic() - self._last_send_s > self.resend_guard_s:
                with self._off_lock:
                    stale = (self._off is not None
                             and time.monotonic() - self._last_send_s > self.resend_guard_s)
                    off = self._off if stale else None
                    if stale:
                        self._off = None
                if off is not None:
                    off.destroy()
                    self.stale_resends_dropped += 1

    # -- teardown ----------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop MAVSDK's setpoint re-sending at once, unsubscribe, and destroy MAVSDK."""
        self.drop_setpoint_resend()
        self._closed.set()
        for plugin in (self._tel, self._action, self._param):
            if plugin is not None:
                with contextlib.suppress(Exception):
                    plugin.destroy()
        self._tel = self._action = self._param = None
        if self._guard is not None:
            self._guard.join(1.0)
            self._guard = None
        with contextlib.suppress(Exception):
            self.mavsdk.destroy()


async def open_mavsdk_session(url: str, *, system_id: int | None = None,
                              component_id: int | None = None, **session_kw) -> MavsdkSession:
    """A ``MavsdkSession`` on ``url`` as MAVSDK takes it (``udpin://127.0.0.1:14540``,
    ``udpout://HOST:PORT``, ``tcpout://HOST:PORT``, ``serial:///dev/ttyAMA0:921600``).

    MAVSDK runs as COMPANION_COMPUTER (component 191 unless ``component_id`` is given). The
    autopilot is found by ``wait_heartbeat`` (FlightManager's CONNECT phase).
    """
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    if system_id is not None:
        cfg.system_id = system_id
    if component_id is not None:
        cfg.component_id = component_id
    mavsdk = Mavsdk(cfg)
    try:
        await mavsdk.add_any_connection(url)
    except Exception:
        mavsdk.destroy()
        raise
    return MavsdkSession(mavsdk, **session_kw)
