"""One MAVLink session with an autopilot (PX4 or ArduPilot), transport-agnostic.

The transport (``offboard.mavlink.open_link``: UDP, TCP or serial) decodes frames with
its per-peer codec and calls :meth:`VehicleSession.handle` with each message; the session
sends message objects through the ``send_msg`` callable it was given (the link packs
them). So the same session runs over any transport and in tests. Everything that crosses
the link, both ways, goes to the ``.tlog`` when one is attached.

The session identifies the autopilot from its HEARTBEAT (the first one from component
1, MAV_COMP_ID_AUTOPILOT1), decodes its mode for that flavour, tracks armed and landed
state, answers with its own HEARTBEAT as MAV_COMP_ID_ONBOARD_COMPUTER (191) at 1 Hz, and
offers awaitable commands (COMMAND_LONG with retries until COMMAND_ACK), parameter
reads/writes and message-interval requests. New vehicle states go to ``on_state``
synchronously from ``on_bytes``: the control loop runs in the receive path, so a
setpoint leaves within microseconds of the telemetry that produced it.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.telemetry import TelemetryIntake
from offboard.mavlink.dialect import Flavor, Mode, decode_mode, set_mode_params
from offboard.mavlink.events import px4_event_text
from offboard.mavlink.tlog import TlogWriter
from offboard.types import Vec3, VehicleState

MAV_RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED", mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED", mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
    6: "CANCELLED",  # MAV_RESULT_CANCELLED: not in pymavlink's dialects (2.4.50)
}
STATUS_TEXTS_KEPT = 200


def vehicle_frame(status: AutopilotStatus, position_ned_m=None):
    """The vehicle's :class:`~offboard.mission.plan_import.LocalFrame` from its reported
    origin, None without an origin.

    Home (what relative altitudes are above) is where the vehicle will take off: on the
    ground and disarmed, its own position now (``position_ned_m``, local NED from the
    origin), since both autopilots set home where they arm (PX4 commander's
    ``HomePosition::setHomePosition`` on arming, ArduPilot's ``set_home_to_current_location``);
    else HOME_POSITION (home = origin until it arrives). PX4's HOME_POSITION is not that
    spot while it sits: for 120 s after each take-off commander moves home's altitude when
    GPS and baro disagree by 1 m (``HomePosition::update``), and on SIH, whose GPS altitude
    is noisy, it jumped 1.4 m either way every 2 s on the ground (measured): a plan placed
    on it flew its relative altitudes 1.4 m off the take-off point."""
    from offboard.mission.plan_import import GeoPoint, LocalFrame, ned_to_geodetic

    if status.origin is None:
        return None
    origin = GeoPoint(*status.origin)
    if (position_ned_m is not None and not status.armed
            and status.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND):
        return LocalFrame(origin, ned_to_geodetic(*position_ned_m, origin))
    return LocalFrame(origin, GeoPoint(*status.home) if status.home else origin)


@dataclass(frozen=True)
class StatusText:
    """What the autopilot said, as STATUSTEXT or as an EVENT (PX4: the only way it says
    why it will not arm on an onboard link, ``offboard.mavlink.events``): when it
    arrived (local clock, s), MAV_SEVERITY (0 EMERGENCY .. 7 DEBUG) and the text (PX4's
    trailing event marker "\\t" removed)."""

    rx_s: float
    severity: int
    text: str


def texts_since(texts: list[StatusText], since_s: float,
                max_severity: int = mavlink.MAV_SEVERITY_WARNING) -> list[str]:
    """The texts that arrived at or after ``since_s`` with severity up to ``max_severity``
    (WARNING and worse by default: PX4's "Preflight Fail: ..." and "Arming denied: ..."
    are CRITICAL), oldest first, duplicates dropped."""
    out: list[str] = []
    for t in texts:
        if t.rx_s >= since_s and t.severity <= max_severity and t.text not in out:
            out.append(t.text)
    return out


class ParamError(RuntimeError):
    """The autopilot answered a PARAM_SET with a different value."""


class CommandError(RuntimeError):
    """A command the autopilot refused or never acknowledged; carries the result code."""

    def __init__(self, command: int, result: int | None, detail: str = "") -> None:
        what = "no COMMAND_ACK" if result is None else MAV_RESULT_NAMES.get(result, str(result))
        super().__init__(f"command {command} {what}{': ' + detail if detail else ''}")
        self.command = command
        self.result = result


@dataclass
class AutopilotStatus:
    """What the latest HEARTBEAT, EXTENDED_SYS_STATE and the estimator's health messages
    said (``offboard.companion.readiness`` reads the latter)."""

    flavor: Flavor | None = None
    system_id: int = 0
    custom_mode: int = 0
    mode: Mode | None = None
    armed: bool = False
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    landed_state_s: float = -math.inf  # when that landed state arrived (EXTENDED_SYS_STATE)
    last_heartbeat_s: float = -math.inf
    system_status: int = mavlink.MAV_STATE_UNINIT  # HEARTBEAT MAV_STATE
    sensors_present: int | None = None  # SYS_STATUS onboard_control_sensors_* bits
    sensors_enabled: int = 0
    sensors_health: int = 0
    estimator_flags: int | None = None  # EKF_STATUS_REPORT (ArduPilot) / ESTIMATOR_STATUS (PX4)
    gps_fix_type: int | None = None  # GPS_RAW_INT
    origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN lat, lon [deg], alt [m]
    home: tuple[float, float, float] | None = None  # HOME_POSITION lat, lon [deg], alt AMSL [m]


class VehicleSession:
    def __init__(
        self,
        send_msg: Callable[[object], int],
        tlog: TlogWriter | None = None,
        clock: Callable[[], float] | None = None,  # default: time.monotonic
        own_ids: tuple[int, int] | None = None,
    ) -> None:
        """``own_ids``: our (system, component) as the link sends them; a COMMAND_ACK
        addressed to anyone else is not ours (None: not checked)."""
        self._send_msg = send_msg
        self.own_ids = own_ids
        self._command_locks: dict[int, asyncio.Lock] = {}
        self.mav = mavlink.MAVLink(None, 0, 0)  # message constructors; the link packs
        self.tlog = tlog
        self.clock = clock if clock is not None else time.monotonic
        self.intake = TelemetryIntake()
        self.status = AutopilotStatus()
        self.on_state: Callable[[VehicleState, float], None] | None = None
        self.status_texts: list[StatusText] = []
        self._waiters: list[tuple[Callable[[object], bool], asyncio.Future]] = []
        self._hb_task: asyncio.Task | None = None
        # the link's drain (Link.drain): what the socket holds, delivered now
        self.drain: Callable[[], int] = lambda: 0

    # -- receive ---------------------------------------------------------------------------

    def handle(self, msg, rx_s: float | None = None) -> None:
        """One decoded message from the autopilot (``rx_s``: receive time, local clock)."""
        if rx_s is None:
            rx_s = self.clock()
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        kind = msg.get_type()
        src_comp = msg.get_srcComponent()
        st = self.status
        if st.flavor is not None and msg.get_srcSystem() != st.system_id:
            return  # another system routed onto this link: not the vehicle (tlog has it)
        if kind == "HEARTBEAT":
            if (src_comp == mavlink.MAV_COMP_ID_AUTOPILOT1
                    and msg.type != mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                flavor = Flavor.from_heartbeat(msg.autopilot)
                if flavor is not None:
                    st.flavor = flavor
                    st.system_id = msg.get_srcSystem()
                    st.custom_mode = msg.custom_mode
                    st.mode = decode_mode(flavor, msg.custom_mode)
                    st.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    st.last_heartbeat_s = rx_s
                    st.system_status = msg.system_status
        elif kind == "EXTENDED_SYS_STATE":
            st.landed_state = msg.landed_state
            st.landed_state_s = rx_s
        elif kind == "SYS_STATUS":
            st.sensors_present = msg.onboard_control_sensors_present
            st.sensors_enabled = msg.onboard_control_sensors_enabled
            st.sensors_health = msg.onboard_control_sensors_health
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            st.estimator_flags = msg.flags
        elif kind == "GPS_RAW_INT":
            st.gps_fix_type = msg.fix_type
        elif kind == "GPS_GLOBAL_ORIGIN":
            st.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "HOME_POSITION":
            st.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "EVENT":
            said = px4_event_text(msg) if src_comp == mavlink.MAV_COMP_ID_AUTOPILOT1 else None
            if said is not None:
                self.status_texts.append(StatusText(rx_s, *said))
                del self.status_texts[:-STATUS_TEXTS_KEPT]
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            if msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                self.status_texts.append(StatusText(rx_s, msg.severity,
                                                    text.rstrip("\x00").rstrip("\t ")))
                del self.status_texts[:-STATUS_TEXTS_KEPT]
        else:
            state = self.intake.handle(msg, rx_s)
            if state is not None and self.on_state is not None:
                self.on_state(state, rx_s)
        if self._waiters:
            for pred, fut in list(self._waiters):
                if not fut.done() and pred(msg):
                    fut.set_result(msg)

    async def wait_for(self, pred: Callable[[object], bool], timeout_s: float):
        """The next message for which ``pred`` is true, or TimeoutError."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiters.append(entry)
        try:
            # asyncio.timeout, not wait_for: Python 3.11's wait_for returns the result of a
            # future that completes in the loop pass in which its task is cancelled, and the
            # cancellation (the operator's Ctrl-C ending a wait) is lost
            async with asyncio.timeout(timeout_s):
                return await fut
        finally:
            self._waiters.remove(entry)

    async def wait_heartbeat(self, timeout_s: float) -> AutopilotStatus:
        """Until an autopilot's HEARTBEAT identifies PX4 or ArduPilot."""
        if self.status.flavor is None:
            await self.wait_for(lambda m: m.get_type() == "HEARTBEAT"
                                and self.status.flavor is not None, timeout_s)
        return self.status

    # -- send ------------------------------------------------------------------------------

    def send(self, msg) -> None:
        self._send_msg(msg)
        if self.tlog is not None and msg.get_msgbuf():
            self.tlog.write(msg.get_msgbuf())

    def start_heartbeat(self) -> None:
        """Our own HEARTBEAT at 1 Hz as an onboard computer (until ``close``)."""
        async def beat() -> None:
            while True:
                self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                    mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE))
                await asyncio.sleep(1.0)

        self._hb_task = asyncio.get_running_loop().create_task(beat())

    def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
            self._hb_task = None

    @property
    def target(self) -> tuple[int, int]:
        return self.status.system_id or 1, mavlink.MAV_COMP_ID_AUTOPILOT1

    async def command(self, command: int, params: tuple[float, ...] = (), timeout_s: float = 1.0,
                      retries: int = 3, progress_timeout_s: float = 10.0) -> int:
        """COMMAND_LONG until its final COMMAND_ACK (MAVLink command protocol): re-sent with
        the confirmation field counting up while no ACK comes; after MAV_RESULT_IN_PROGRESS
        not re-sent but waited for, up to ``progress_timeout_s`` since the last progress
        ACK. Raises CommandError unless the final result is ACCEPTED."""
        p = tuple(params) + (0.0,) * (7 - len(params))
        sys_id, comp_id = self.target

        own = self.own_ids

        def is_ack(m) -> bool:
            # the answer to this command: from its target, to us (MAVLink 2's target fields;
            # 0 where the sender leaves them empty)
            return (m.get_type() == "COMMAND_ACK" and m.command == command
                    and m.get_srcSystem() == sys_id and m.get_srcComponent() == comp_id
                    and (own is None or (getattr(m, "target_system", 0) in (0, own[0])
                                         and getattr(m, "target_component", 0) in (0, own[1]))))

        # one command of an id in flight at a time: an ACK carries only the id (HOLD and
        # LAND are both DO_SET_MODE), so two at once could take each other's answer
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        async with lock:
            return await self._command(command, p, sys_id, comp_id, is_ack, timeout_s,
                                       retries, progress_timeout_s)

    async def _command(self, command: int, p: tuple[float, ...], sys_id: int, comp_id: int,
                       is_ack: Callable[[object], bool], timeout_s: float, retries: int,
                       progress_timeout_s: float) -> int:
        sent_s = self.clock()
        for attempt in range(retries):
            self.send(self.mav.command_long_encode(sys_id, comp_id, command, attempt, *p))
            try:
                ack = await self.wait_for(is_ack, timeout_s)
            except TimeoutError:
                continue
            while ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                try:
                    ack = await self.wait_for(is_ack, progress_timeout_s)
                except TimeoutError:
                    raise CommandError(command, mavlink.MAV_RESULT_IN_PROGRESS,
                                       f"in progress, no final ACK within "
                                       f"{progress_timeout_s:.0f} s") from None
            if ack.result != mavlink.MAV_RESULT_ACCEPTED:
                # The autopilot's reasons come as STATUSTEXT just before the ACK (PX4:
                # "Preflight Fail: ...", then "Arming denied: ..."); a moment more for
                # texts sent after it.
                await asyncio.sleep(0.05)
                raise CommandError(command, ack.result,
                                   "; ".join(texts_since(self.status_texts, sent_s)))
            return ack.result
        raise CommandError(command, None, f"after {retries} tries")

    async def arm(self, arm: bool = True) -> None:
        """Arm or disarm; accepted, the armed state is taken from the ACK at once (the next
        HEARTBEAT, up to 1 s later, confirms it)."""
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,))
        self.status.armed = arm

    async def set_mode(self, mode: Mode) -> None:
        if self.status.flavor is None:
            raise CommandError(mavlink.MAV_CMD_DO_SET_MODE, None, "autopilot not identified")
        await self.command(mavlink.MAV_CMD_DO_SET_MODE, set_mode_params(self.status.flavor, mode))

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate_hz))

    async def request_prearm_report(self) -> None:
        """MAV_CMD_RUN_PREARM_CHECKS: PX4 runs its health and arming checks and reports
        every failing one as STATUSTEXT ("Preflight Fail: ...", commander
        ``HealthAndArmingChecks::update(force_reporting)``). ArduPilot answers it too
        (its pre-arm failures as "PreArm: ..." texts)."""
        await self.command(mavlink.MAV_CMD_RUN_PREARM_CHECKS)

    async def request_origin(self) -> None:
        """Ask for GPS_GLOBAL_ORIGIN and HOME_POSITION (MAV_CMD_REQUEST_MESSAGE): the
        frame of LOCAL_POSITION_NED and of relative altitudes (``status.origin/home``)."""
        for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                       mavlink.MAVLINK_MSG_ID_HOME_POSITION):
            await self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(msg_id),))

    async def read_param(self, name: str, timeout_s: float = 1.0, retries: int = 3) -> float:
        sys_id, comp_id = self.target
        for _ in range(retries):
            self.send(self.mav.param_request_read_encode(sys_id, comp_id, name.encode(), -1))
            try:
                msg = await self.wait_for(lambda m: m.get_type() == "PARAM_VALUE"
                                          and _param_id(m) == name, timeout_s)
            except TimeoutError:
                continue
            return self._decode_param(msg.param_value, msg.param_type)
        raise TimeoutError(f"parameter {name}: no PARAM_VALUE after {retries} requests")

    async def write_param(self, name: str, value: float, integer: bool,
                          timeout_s: float = 1.0, retries: int = 3) -> float:
        """PARAM_SET until the autopilot echoes the parameter (PARAM_VALUE), re-sent up to
        ``retries`` times; returns the value it now has. ParamError when it kept another
        value (out of range, read-only), TimeoutError when it never answered."""
        ptype = mavlink.MAV_PARAM_TYPE_INT32 if integer else mavlink.MAV_PARAM_TYPE_REAL32
        wire = self._encode_param(value, ptype)
        sys_id, comp_id = self.target
        for _ in range(retries):
            self.send(self.mav.param_set_encode(sys_id, comp_id, name.encode(), wire, ptype))
            try:
                msg = await self.wait_for(lambda m: m.get_type() == "PARAM_VALUE"
                                          and _param_id(m) == name, timeout_s)
            except TimeoutError:
                continue
            got = self._decode_param(msg.param_value, msg.param_type)
            if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
                raise ParamError(f"parameter {name}: set to {value:g}, the autopilot kept "
                                 f"{got:g}")
            return got
        raise TimeoutError(f"parameter {name}: no PARAM_VALUE after {retries} PARAM_SETs")

    def _decode_param(self, value: float, ptype: int) -> float:
        # PX4 sends integers byte-wise in the float field; ArduPilot casts them.
        if ptype == mavlink.MAV_PARAM_TYPE_INT32 and self.status.flavor is Flavor.PX4:
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return float(value)

    def _encode_param(self, value: float, ptype: int) -> float:
        if ptype == mavlink.MAV_PARAM_TYPE_INT32 and self.status.flavor is Flavor.PX4:
            return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
        return float(value)

    def send_rates_thrust(self, time_boot_ms: int, rates_rad_s: Vec3, thrust: float) -> None:
        """SET_ATTITUDE_TARGET with body rates + collective thrust, attitude ignored."""
        sys_id, comp_id = self.target
        # type_mask: attitude ignored, body rates and thrust used (PX4 mavlink_receiver.cpp:
        # rates when neither roll- nor pitch-rate ignore bit is set)
        self.send(self.mav.set_attitude_target_encode(
            time_boot_ms & 0xFFFFFFFF, sys_id, comp_id,
            mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
            rates_rad_s[0], rates_rad_s[1], rates_rad_s[2], thrust))


def _param_id(msg) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode(errors="replace")
    return pid.rstrip("\x00")
