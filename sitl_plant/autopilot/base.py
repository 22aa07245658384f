"""What both emulated autopilots share: plant, sensors, mixer, modes, arming, takeoff,
land, RTL, faults. Each autopilot's own rules (parameters, mode encoding, offboard/guided
setpoint semantics, failsafes) are in ``px4.py`` and ``ardupilot.py``, which cite the
autopilot's source they follow; :func:`sitl_plant.autopilot.make_autopilot` picks one.

Pure: no sockets, no clock. :meth:`Autopilot.step` advances simulated time by one plant
step (1 ms); every time-out (setpoint loss, auto-disarm) is in simulated time, so the
MAVLink server can run it in real time, accelerated, or in lockstep from a test.

Per step: the sensors' measurement feeds the flavour's own rate controller (PX4's
``mc_rate_control`` in ``px4.py``, ArduPilot's ``AC_AttitudeControl`` rate path in
``ardupilot.py``; ``_rate_control``) and the flavour's own mixer at 1 kHz (PX4's
``ControlAllocationSequentialDesaturation``, ArduPilot's ``AP_MotorsMatrix``; ``_mix``),
which hands each motor its share of linear thrust. The rate setpoint and normalized
thrust come either from the offboard stream (PX4 OFFBOARD, ArduPilot GUIDED) or from the
autopilot's own position controller for takeoff, hold, land, RTL and position targets:
PX4's ``PositionControl`` with its defaults (``px4_control.py``, 250 Hz; the ArduPilot
flavour flies it too, ArduPilot's ``AC_PosControl`` is not modelled), whose thrust is
linear and scaled by the flavour's hover parameter (MPC_THR_HOVER / MOT_THST_HOVER), so
setting it changes behaviour; the linear thrust reaches the motors through the
flavour's thrust curve parameter (THR_MDL_FAC / MOT_THST_EXPO) and their true curve.

Attitude targets (SET_ATTITUDE_TARGET with the attitude used, and the built-in
controller's) are flown by the flavour's attitude law into its rate loop
(``_fly_attitude``): PX4's ``AttitudeControl`` (MC_ROLL_P / MC_PITCH_P / MC_YAW_P
4.0 / 4.0 / 2.8, MC_YAW_WEIGHT 0.4, 250 Hz), ArduPilot's ``input_quaternion``.
Nothing here uses the companion's controllers or thrust model.
Faults (``offboard.config.faults``) are scheduled with :meth:`Autopilot.schedule_fault`.
Disarmed, the rotors are commanded 0 and spin down through the plant's motor model, then
stop (``motor_efficiency`` 0, see :meth:`Autopilot._apply_motor_efficiency`).

Facts checked against the autopilots are cited in ``/work/shared/PROTOCOL_NOTES.md``
(custom_mode union: PX4 ``px4_custom_mode.h``; offboard rules and COM_OBL_RC_ACT:
``commander_params.c``; SET_ATTITUDE_TARGET type_mask: ``mavlink_receiver.cpp``;
ArduPilot mode numbers: ``ArduCopter/mode.h``).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.config.faults import FaultEvent, FaultKind, FaultLogEntry
from offboard.control.cascade import ControllerConfig
from offboard.mavlink.dialect import Flavor, Mode
from offboard.types import ZERO3, Quat, Vec3
from sitl_plant.autopilot.px4_control import AttitudeSetpoint, PositionControl, PositionGains
from sitl_plant.physics import (
    GustEvent,
    Measurement,
    QuadrotorPlant,
    SensorConfig,
    Sensors,
    VehicleConfigError,
    VehicleParams,
    WindConfig,
    WindField,
)

PLANT_DT_S = 0.001
"""Plant and inner-loop step [s] (1 kHz, as PX4's rate controller on a fast IMU)."""
OUTER_EVERY = 4
"""The built-in position controller runs every 4th step (250 Hz)."""

# MAV_RESULT under the names the package exports (the link and the tests use them).
RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
RESULT_DENIED = mavlink.MAV_RESULT_DENIED
RESULT_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
RESULT_FAILED = mavlink.MAV_RESULT_FAILED

ARM_FORCE_MAGIC = 21196  # param2 forcing arm/disarm: in the MAV_CMD's text only, no enum

# type_mask bits: SET_ATTITUDE_TARGET's (ATTITUDE_TARGET_TYPEMASK) and
# SET_POSITION_TARGET_LOCAL_NED's (POSITION_TARGET_TYPEMASK)
ROLL_PITCH_RATE_IGNORE = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                          | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)
YAW_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
RATES_IGNORE = ROLL_PITCH_RATE_IGNORE | YAW_RATE_IGNORE
THRUST_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
_POSITION_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VELOCITY_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_ACCELERATION_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                        | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                        | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)

ESTIMATE_GATED = frozenset({"LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT"})
"""Messages the default :meth:`Autopilot.telemetry_available` holds back until the
estimator has a position."""

TAKEOFF_CLIMB_M_S = 1.5  # PX4 MPC_TKO_SPEED default
DEFAULT_TAKEOFF_ALT_M = 2.5  # PX4 MIS_TAKEOFF_ALT default, used when param7 is NaN
TAKEOFF_DONE_M = 0.1  # takeoff complete within this of the target altitude
RTL_ARRIVED_M = 0.5  # RTL switches to landing within this horizontal distance of home
ESTIMATOR_INIT_S = 0.5  # pre-arm: no position estimate before this much simulated time
HOME_ALT_AMSL_M = 0.0
"""Stated geodetic origin: home is at 0 m AMSL, so PX4's AMSL takeoff altitude (param7)
equals the height above home."""
SPUN_DOWN_FRACTION = 1.01
"""Disarmed rotors count as stopped once within 1 % of the plant's idle clamp."""
NAN3: Vec3 = (math.nan, math.nan, math.nan)
NAN4: Quat = (math.nan, math.nan, math.nan, math.nan)
_HALF_STEP_S = 0.5 * PLANT_DT_S  # fault windows are compared to the clock with this slack

@dataclass(frozen=True, slots=True)
class ParamSpec:
    default: float
    minimum: float
    maximum: float
    is_int: bool
    description: str


@dataclass(frozen=True, slots=True)
class CommandResult:
    result: int  # MAV_RESULT
    reason: str = ""


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED, NED; ``None`` where the type_mask ignores it."""

    position_m: Vec3 | None
    velocity_m_s: Vec3
    acceleration_m_s2: Vec3
    yaw_rad: float | None
    yaw_rate_rad_s: float
    t_s: float
    type_mask: int = 0


class AttitudeTargetEcho(NamedTuple):
    """What the attitude/rate loops follow, for ATTITUDE_TARGET (id 83).

    ``q`` body FRD -> NED (NaN when the attitude is not controlled: rate targets);
    ``body_rates_rad_s`` the rate setpoint or feed-forward [rad/s] (NaN where ignored);
    ``thrust`` normalized 0..1 (ArduPilot climb-rate mode: the field as received);
    ``type_mask`` as ATTITUDE_TARGET's (1, 2, 4 rates, 64 thrust, 128 attitude ignored).
    """

    time_s: float
    q: Quat
    body_rates_rad_s: Vec3
    thrust: float
    type_mask: int


class PositionTargetEcho(NamedTuple):
    """The position target being flown, for POSITION_TARGET_LOCAL_NED (id 85), LOCAL_NED.

    NED [m, m/s, m/s^2, rad, rad/s]; NaN where the ``type_mask`` ignores a field (bits
    as SET_POSITION_TARGET_LOCAL_NED: 1-4 position, 8-32 velocity, 64-256 acceleration,
    1024 yaw, 2048 yaw rate).
    """

    time_s: float
    type_mask: int
    position_m: Vec3
    velocity_m_s: Vec3
    acceleration_m_s2: Vec3
    yaw_rad: float
    yaw_rate_rad_s: float


class Autopilot:
    """One emulated autopilot and its airframe, advanced by :meth:`step` (1 ms).

    Abstract: ``Px4Autopilot`` and ``ArduPilotAutopilot`` fill in the flavour's hooks
    (``flavor``, ``initial_mode``, ``land_disarm_s``, ``land_speed_m_s``, ``param_specs``,
    ``custom_mode``, ``set_custom_mode``, ``set_attitude_target`` and the
    ``_attitude_control`` that flies it, and the small ``_*_denial`` / ``_*_mode`` rules).

    ``cfg`` (the companion's controller configuration) decides nothing here any more:
    each flavour runs its autopilot's own controllers with the autopilot's parameters;
    it is kept as ``cfg`` for callers.

    For the link layer (read-only): ``attitude_target`` and ``position_target`` (the
    targets being applied, to echo as ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED),
    ``telemetry_suppressed`` (a telemetry-dropout fault is active: send no telemetry),
    ``fault_log``; faults are added with :meth:`schedule_fault`.
    """

    flavor: ClassVar[Flavor]
    initial_mode: ClassVar[Mode]
    land_disarm_s: float
    """Time on the ground after a landing before the auto-disarm [s] (<= 0: never)."""
    land_speed_m_s: float
    """The final descent's speed in LAND and RTL [m/s] (MPC_LAND_SPEED / LAND_SPEED)."""
    telemetry_tick_s: ClassVar[float] = PLANT_DT_S
    """The scheduler period [s] at which the autopilot checks its telemetry streams: a
    message is sent at the first tick at or after it is due."""
    telemetry_send_order: ClassVar[tuple[str, ...]] = ()
    """MAVLink message names in the order one tick sends them (others go after, by
    id); empty: in the order the streams were set up."""
    telemetry_shared_phase: ClassVar[bool] = False
    """Streams of equal interval are sent together (one schedule per interval), as
    ArduPilot's stream buckets do; False: each stream keeps its own schedule."""
    telemetry_stream_rule: ClassVar[str] = "deadline"
    """How the link schedules streams (``sitl_plant.mavlink_link``): ``"deadline"``, each
    due one interval after the last; ``"px4"``, PX4's ``MavlinkStream::update``."""
    telemetry_topics: ClassVar[dict[str, tuple[float, float]]] = {}
    """With the ``"px4"`` rule: MAVLink name -> (period, phase) [s] of the data it carries
    (a uORB topic), a multiple of the tick; the message is sent only on such ticks. The
    others have new data on every tick."""
    announces_origin: ClassVar[bool] = True
    """GPS_GLOBAL_ORIGIN and HOME_POSITION are sent once, unasked, when the origin is set
    (ArduPilot); PX4 streams them instead."""

    def __init__(
        self,
        vehicle: VehicleParams,
        cfg: ControllerConfig,
        seed: int = 0,
        sensors: SensorConfig | None = None,
        wind: WindConfig | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.cfg = cfg
        self.wind = WindField(wind or WindConfig(), seed)
        self.plant = QuadrotorPlant(vehicle, self.wind, dt_s=PLANT_DT_S, ground=True)
        self.sensors = Sensors(sensors or SensorConfig(), seed, PLANT_DT_S)
        self.sensors.record(self.plant)
        self.measurement = self.sensors.measure()
        self.reported = self.measurement  # what telemetry reports (``[sensors]
        # telemetry_delay_s`` older than what the autopilot's own loops use)
        self._specs = self.param_specs(vehicle)
        self.params: dict[str, float] = {k: s.default for k, s in self._specs.items()}
        self._apply_airframe_params(vehicle)
        self._pos_ctrl = self._make_pos_ctrl()
        self.armed = False
        self.armed_at_s = -math.inf
        self.mode = self.initial_mode
        self.airborne = False
        # (MAV_SEVERITY, text), drained by the links; bounded for lockstep use without one
        self.status_texts: deque[tuple[int, str]] = deque(maxlen=64)
        self._steps = 0
        self._target: Vec3 = ZERO3
        self._target_yaw = 0.0
        self._ref_z = 0.0
        self._ref_vz = 0.0
        self._rate_cmd: Vec3 = ZERO3
        # An attitude command for the flavour's inner loop, with ``_rate_cmd`` as its
        # feed-forward (ArduPilot's input_quaternion); None: ``_rate_cmd`` alone. Only the
        # offboard attitude branch of :meth:`step` sets it.
        self._att_cmd: Quat | None = None
        self._thrust_u = 0.0
        self._landed_since: float | None = None
        self._takeoff_target_z: float | None = None
        self._attitude_sp: Any = None  # the flavour's attitude/rate setpoint
        self._position_sp: PositionTarget | None = None
        self._climb_int = 0.0
        self._last_sp_s: float | None = None
        self._att_echo: AttitudeTargetEcho | None = None
        self._pos_echo: PositionTargetEcho | None = None
        # Faults: every scheduled event, the ones currently active, the transitions.
        self._faults: list[FaultEvent] = []
        self._active_faults: list[FaultEvent] = []
        self._fault_pending: list[FaultEvent] = []  # not started yet
        self._next_fault_s = math.inf  # the next start or end, to skip the check per step
        self.fault_log: list[FaultLogEntry] = []
        self._spike: tuple[Vec3, Vec3, Vec3] | None = None  # position, velocity, gyro
        self._telemetry_suppressed = False
        self._fault_efficiency: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
        self._spun_down = False
        self._apply_motor_efficiency()

    # -- time ---------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time since start [s]."""
        return self.plant.t_s

    def step(self) -> None:
        """Advance one plant step of 1 ms: supervision, control, physics, sensors."""
        k = self._steps
        self._supervise()
        meas = self.sensors.measure()
        rep = self.sensors.measure_reported() if self.sensors.telemetry_delay_steps else None
        if self._spike is not None:
            meas = self._spiked(meas)
            rep = None if rep is None else self._spiked(rep)
        self.measurement = meas
        self.reported = meas if rep is None else rep
        rotor_cmd: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # clamped to idle by the plant
        if self.armed and self.mode is Mode.OFFBOARD and self._position_sp is not None:
            if k % OUTER_EVERY == 0:
                self._position_target_control(meas)
            fly = self.airborne
        elif self.armed and self.mode is Mode.OFFBOARD and self._attitude_sp is not None:
            self._attitude_control(k, meas)
            fly = self.airborne
        elif self.armed and self.airborne:
            if k % OUTER_EVERY == 0:
                self._position_control(meas)
            fly = True
        else:
            fly = False
        if fly:
            control = self._rate_control(meas)
            # Setpoint thrust is linear thrust, a fraction of the maximum (both autopilots);
            # the mixer splits it, then the output stage applies the thrust curve per motor.
            motors = self._mix(min(1.0, max(0.0, self._thrust_u)), control)
            rotor_cmd = self._motor_outputs(motors)
        if not self.armed and not self._spun_down:
            self._apply_motor_efficiency()
        self.wind.step(PLANT_DT_S)
        self.plant.step(rotor_cmd)
        self.sensors.record(self.plant)
        self._steps += 1
        if self.t_s >= self._next_fault_s - _HALF_STEP_S:
            self._update_faults()

    def run_for(self, duration_s: float) -> None:
        """Lockstep helper: advance ``duration_s`` of simulated time."""
        for _ in range(int(round(duration_s / PLANT_DT_S))):
            self.step()

    # -- state for telemetry --------------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode of the current mode, in this flavour's encoding."""
        raise NotImplementedError

    @property
    def landed_state(self) -> int:
        if not self.airborne:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Mode.LAND or (self.mode is Mode.RTL and self._ref_vz > 0.0):
            return mavlink.MAV_LANDED_STATE_LANDING
        if self.mode is Mode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR

    @property
    def attitude_target(self) -> AttitudeTargetEcho | None:
        """The attitude/rate target being applied (for ATTITUDE_TARGET), None when
        disarmed or on the ground with no target: offboard attitude or rate setpoints
        (stamped when received) or the built-in controller's output (250 Hz).
        ``(time_s, q, body_rates_rad_s, thrust, type_mask)``."""
        return self._att_echo if self.armed else None

    @property
    def position_target(self) -> PositionTargetEcho | None:
        """The position target being flown (for POSITION_TARGET_LOCAL_NED), None when
        none is: an offboard SET_POSITION_TARGET_LOCAL_NED as received (ignored fields
        NaN), or the built-in controller's reference in takeoff/hold/land/RTL (type_mask
        0). ``(time_s, type_mask, position_m, velocity_m_s, acceleration_m_s2, yaw_rad,
        yaw_rate_rad_s)``."""
        return self._pos_echo if self.armed else None

    @property
    def telemetry_suppressed(self) -> bool:
        """True while a ``telemetry_dropout`` fault is active: the link sends nothing."""
        return self._telemetry_suppressed

    @property
    def faults(self) -> tuple[FaultEvent, ...]:
        """Every scheduled fault, in scheduling order."""
        return tuple(self._faults)

    @property
    def active_faults(self) -> tuple[FaultEvent, ...]:
        """The faults active now."""
        return tuple(self._active_faults)

    # -- commands ------------------------------------------------------------------------

    def command(self, command_id: int, params: tuple[float, ...]) -> CommandResult:
        """COMMAND_LONG/COMMAND_INT ``command_id`` with ``params`` (7 floats)."""
        p = (tuple(params) + (0.0,) * 7)[:7]
        if command_id == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(p[1]) == ARM_FORCE_MAGIC
            return self.arm(force) if p[0] >= 0.5 else self.disarm(force)
        if command_id == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self._refuse(RESULT_UNSUPPORTED, "only custom modes are supported")
            return self.set_custom_mode(self._custom_mode_of_command(p))
        if command_id == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p[6])
        if command_id == mavlink.MAV_CMD_NAV_LAND:
            return self.set_mode(Mode.LAND)
        if command_id == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode(Mode.RTL)
        return CommandResult(RESULT_UNSUPPORTED, f"command {command_id} not supported")

    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return CommandResult(RESULT_ACCEPTED)
        if not force:
            if not self.position_valid:
                return self._refuse(self.no_position_result, self.no_position_text)
            if self.mode in (Mode.LAND, Mode.RTL):
                return self._refuse(RESULT_DENIED, "Arming denied: mode not armable")
            denial = self._arm_denial()
            if denial is not None:
                return denial
        self.armed = True
        self.armed_at_s = self.t_s
        self._landed_since = self.t_s
        self._apply_motor_efficiency()
        self._note(mavlink.MAV_SEVERITY_INFO, "Armed")
        return CommandResult(RESULT_ACCEPTED)

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult(RESULT_ACCEPTED)
        if self.airborne and not force:
            return self._refuse(RESULT_DENIED, "Disarming denied: not landed")
        self._disarm("Disarmed")
        return CommandResult(RESULT_ACCEPTED)

    def set_custom_mode(self, custom_mode: int) -> CommandResult:
        """A HEARTBEAT/SET_MODE custom_mode number of this flavour."""
        raise NotImplementedError

    def set_attitude_target(self, type_mask: int, body_rates_rad_s: Vec3,
                            thrust: float, q: Quat | None = None) -> bool:
        """SET_ATTITUDE_TARGET as this flavour applies it; False when it is not taken."""
        raise NotImplementedError

    def set_mode(self, mode: Mode) -> CommandResult:
        if mode is self.mode:
            return CommandResult(RESULT_ACCEPTED)
        denial = self._mode_denial(mode)
        if denial is not None:
            return denial
        if mode is Mode.TAKEOFF:
            return self.takeoff(float("nan"))
        if mode in (Mode.LAND, Mode.RTL) and not self.airborne:
            self.mode = mode
            if self.armed:
                self._disarm("Disarmed: landed")
            return CommandResult(RESULT_ACCEPTED)
        if self.mode is Mode.OFFBOARD:
            self._pos_ctrl.reset()  # its integrators are stale after offboard flight
            self._attitude_sp = None
            self._position_sp = None
        self.mode = mode
        self._hold_here()
        if mode is Mode.LAND:
            self._ref_vz = self.land_speed_m_s
        elif mode is Mode.RTL:
            self._target = (0.0, 0.0, self._target[2])
        return CommandResult(RESULT_ACCEPTED)

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF: climb to ``altitude_m`` above home, then hold."""
        if not self.armed:
            return self._refuse(RESULT_DENIED, "Takeoff denied: disarmed")
        denial = self._takeoff_denial()
        if denial is not None:
            return denial
        alt = DEFAULT_TAKEOFF_ALT_M if math.isnan(altitude_m) else altitude_m - HOME_ALT_AMSL_M
        if not 0.5 <= alt <= 100.0:
            return self._refuse(RESULT_DENIED, f"Takeoff denied: altitude {alt:.1f} m")
        if not self.airborne:
            self._start_flying()
        self._hold_here()
        self._attitude_sp = None
        self.mode = Mode.TAKEOFF
        self._takeoff_target_z = -alt
        self._ref_vz = -TAKEOFF_CLIMB_M_S
        return CommandResult(RESULT_ACCEPTED)

    def set_position_target(self, type_mask: int, position_m: Vec3, velocity_m_s: Vec3,
                            acceleration_m_s2: Vec3, yaw_rad: float,
                            yaw_rate_rad_s: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED frame), flown by the built-in
        position controller: PX4 in OFFBOARD (it counts as an offboard signal),
        ArduPilot in GUIDED. type_mask bits 1-4 ignore position, 8-32 velocity,
        64-256 acceleration, 1024 yaw, 2048 yaw rate; an ignored vector is zero
        feed-forward (position: hold the current one). Returns False when not taken.
        """
        values = (*position_m, *velocity_m_s, *acceleration_m_s2)
        use_pos = not type_mask & _POSITION_IGNORE
        use_vel = not type_mask & _VELOCITY_IGNORE
        use_acc = not type_mask & _ACCELERATION_IGNORE
        given = (values[0:3] if use_pos else ()) + (values[3:6] if use_vel else ()) + (
            values[6:9] if use_acc else ())
        if not given or not all(math.isfinite(v) for v in given):
            return False
        if not self._accept_position_target():
            return False
        t = self.t_s
        use_yaw = not type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        use_rate = not type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        yaw = yaw_rad if use_yaw and math.isfinite(yaw_rad) else None
        rate = yaw_rate_rad_s if use_rate and math.isfinite(yaw_rate_rad_s) else 0.0
        self._position_sp = PositionTarget(
            tuple(position_m) if use_pos else None,
            tuple(velocity_m_s) if use_vel else ZERO3,
            tuple(acceleration_m_s2) if use_acc else ZERO3, yaw, rate, t, type_mask)
        self._attitude_sp = None
        if self.mode is not Mode.OFFBOARD:
            return True  # PX4: streamed before the switch, not applied yet
        self._pos_echo = PositionTargetEcho(
            t, type_mask, tuple(position_m) if use_pos else NAN3,
            tuple(velocity_m_s) if use_vel else NAN3,
            tuple(acceleration_m_s2) if use_acc else NAN3,
            math.nan if yaw is None else yaw, rate if use_rate else math.nan)
        return True

    # -- parameters ----------------------------------------------------------------------

    def param_spec(self, name: str) -> ParamSpec | None:
        return self._specs.get(name)

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter (clamped to its range); False for an unknown name or NaN."""
        spec = self._specs.get(name)
        if spec is None or not math.isfinite(value):
            return False
        v = min(spec.maximum, max(spec.minimum, value))
        if v != value:
            self._note(mavlink.MAV_SEVERITY_WARNING, f"{name} clamped to {v:g}")
        self.params[name] = float(round(v)) if spec.is_int else v
        self._pos_ctrl = self._make_pos_ctrl()
        return True

    def _apply_airframe_params(self, vehicle: VehicleParams) -> None:
        """The preset's ``[autopilot_params.<flavour>]``: parameter defaults the airframe
        sets, as a PX4 airframe file's ``param set-default``; a name this flavour does not
        serve or a value outside its range is an error naming the preset."""
        for flavour, name, value in vehicle.autopilot_params:
            if flavour != self.flavor.value:
                continue
            spec = self._specs.get(name)
            if spec is None or not spec.minimum <= value <= spec.maximum:
                allowed = "unknown name" if spec is None else \
                    f"allowed {spec.minimum:g} .. {spec.maximum:g}"
                raise VehicleConfigError(f"{vehicle.source}: autopilot_params.{flavour}."
                                         f"{name} = {value!r} ({allowed})")
            self.params[name] = float(value)

    # -- the flavour's rules (overridden in px4.py / ardupilot.py) ------------------------

    no_position_result: ClassVar[int] = RESULT_TEMPORARILY_REJECTED
    no_position_text: ClassVar[str] = "Arming denied: no position estimate yet"

    @property
    def booting(self) -> bool:
        """HEARTBEAT says MAV_STATE_BOOT."""
        return False

    @property
    def position_valid(self) -> bool:
        """The estimator has a local position (LOCAL_POSITION_NED is sent, arming allowed)."""
        return self.t_s >= ESTIMATOR_INIT_S

    @property
    def origin_valid(self) -> bool:
        """The estimator has a geodetic origin (GPS_GLOBAL_ORIGIN, HOME_POSITION)."""
        return self.position_valid

    @property
    def gps_fix_type(self) -> int:
        return mavlink.GPS_FIX_TYPE_3D_FIX

    estimator_message: ClassVar[str] = "ESTIMATOR_STATUS"
    """The message that carries ``estimator_flags`` (PX4 ESTIMATOR_STATUS, ArduPilot
    EKF_STATUS_REPORT)."""

    @property
    def estimator_flags(self) -> int:
        """Estimator flags (ESTIMATOR_STATUS_FLAGS, whose low bits EKF_STATUS_FLAGS share):
        attitude, velocities and vertical position in constant-position mode (167) until
        the position estimate, then with horizontal position and its prediction (831)."""
        return 831 if self.position_valid else 167

    @property
    def system_status(self) -> int:
        """HEARTBEAT ``system_status`` (MAV_STATE): BOOT while booting, ACTIVE armed,
        STANDBY otherwise (ArduPilot's rule; PX4's is its own, ``px4.py``)."""
        if self.booting:
            return mavlink.MAV_STATE_BOOT
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    @property
    def base_mode(self) -> int:
        """HEARTBEAT ``base_mode``: MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SAFETY_ARMED when
        armed (the flavours may add the mode's flags)."""
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed

    @property
    def sys_status_sensors(self) -> tuple[int, int, int] | None:
        """SYS_STATUS ``onboard_control_sensors_present / enabled / health`` as this
        autopilot reports them; None: the link's generic set (every sensor present and
        healthy, the pre-arm bit healthy once the position is valid)."""
        return None

    def telemetry_available(self, name: str) -> bool:
        """Whether the autopilot has message ``name`` (MAVLink name) to send now: no local
        or global position before the estimator has one (ArduPilot sends no
        LOCAL_POSITION_NED before its EKF has an origin and a position)."""
        return name not in ESTIMATE_GATED or self.position_valid

    @property
    def reported_rates_rad_s(self) -> Vec3:
        """The body rates telemetry reports (ATTITUDE, ATTITUDE_QUATERNION): the gyro."""
        return self.reported.gyro_rad_s

    @classmethod
    def param_specs(cls, vehicle: VehicleParams) -> dict[str, ParamSpec]:
        """The parameters this flavour serves, with defaults for ``vehicle``."""
        raise NotImplementedError

    def _custom_mode_of_command(self, params: tuple[float, ...]) -> int:
        """MAV_CMD_DO_SET_MODE params -> this flavour's custom_mode number."""
        raise NotImplementedError

    def _attitude_control(self, step: int, meas: Measurement) -> None:
        """Fly ``_attitude_sp`` (set by ``set_attitude_target``) at plant step ``step``."""
        raise NotImplementedError

    def _builtin_hover_and_tilt(self) -> tuple[float, float]:
        """(hover thrust, max tilt [rad]) of the built-in controller."""
        raise NotImplementedError

    def _curve_param(self) -> float:
        """The autopilot's thrust-curve parameter (THR_MDL_FAC / MOT_THST_EXPO)."""
        raise NotImplementedError

    def _arm_denial(self) -> CommandResult | None:
        return None

    def _mode_denial(self, mode: Mode) -> CommandResult | None:
        return None

    def _takeoff_denial(self) -> CommandResult | None:
        return None

    def _accept_position_target(self) -> bool:
        return True

    def _mode_after_disarm(self) -> Mode:
        return self.mode

    def _mode_after_takeoff(self) -> Mode:
        return Mode.HOLD

    def descent_speed_m_s(self, height_m: float) -> float:
        """The descent's speed in LAND and RTL at ``height_m`` above home [m/s]: the final
        speed all the way down, unless the flavour slows down in steps (PX4)."""
        return self.land_speed_m_s

    def _position_gains(self) -> PositionGains | None:
        """The autopilot's own position controller's gains and limits from its
        parameters (None: ``PositionGains``' defaults)."""
        return None

    def _supervise_setpoints(self, t: float) -> None:
        """Per-step setpoint-loss rules of the flavour (before the landing rules)."""

    # -- internals -----------------------------------------------------------------------

    def _make_pos_ctrl(self) -> PositionControl:
        # The autopilot's own position controller (takeoff, hold, land, position targets)
        # outputs linear thrust scaled by its hover parameter, as PX4's and ArduPilot's do.
        hover, tilt = self._builtin_hover_and_tilt()
        return PositionControl(hover, tilt, self._position_gains())

    def _fly_attitude(self, sp: AttitudeSetpoint, meas: Measurement) -> Vec3:
        """The flavour's attitude law for its own controller's attitude setpoint: sets
        ``_rate_cmd`` / ``_att_cmd`` and ``_thrust_u``; returns the body-rate command
        it starts from (for the echoed target)."""
        raise NotImplementedError

    def _rate_control(self, meas: Measurement) -> Vec3:
        """The inner loop: the flavour's roll, pitch, yaw torque outputs for ``_rate_cmd``
        (or ``_att_cmd``), in its own normalized units (what its mixer takes)."""
        raise NotImplementedError

    def _mix(self, thrust: float, control: Vec3) -> tuple[float, ...]:
        """The flavour's mixer: collective linear thrust (0..1 of the maximum) and the rate
        loop's outputs to each motor's linear thrust (0..1 of one motor's maximum), in the
        plant's motor order (1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear
        right CW: PX4's quad X and ArduPilot's MOTOR_FRAME_TYPE_X number them alike). It
        reports what it could not give to the rate loop (anti-windup)."""
        raise NotImplementedError

    def _motor_outputs(self, motor_thrust: tuple[float, ...]) -> tuple[float, ...]:
        """Output stage and motors: each motor's share of linear thrust (the mixer's) goes
        through the autopilot's inverse thrust curve (``_curve_param``) to an actuator
        command, which the motor turns into thrust by its *true* curve
        (``VehicleParams.thrust_fraction``). Rotor speeds out [rad/s] (the plant holds a
        spinning motor at its idle speed); linear when the parameter matches the motors,
        off by the mismatch when it does not."""
        p = self._curve_param()
        v = self.vehicle
        w_max = v.rotor_speed_max_rad_s
        if p == v.thrust_curve_factor:
            return tuple(w_max * math.sqrt(min(1.0, max(0.0, r))) for r in motor_thrust)
        b = 1.0 - p
        out = []
        for r in motor_thrust:
            if r <= 0.0:
                out.append(0.0)
                continue
            r = min(1.0, r)  # linear thrust fraction asked of this motor
            a = 2.0 * r / (b + math.sqrt(b * b + 4.0 * p * r))  # p a^2 + b a = r
            out.append(w_max * math.sqrt(max(0.0, v.thrust_fraction(min(1.0, a)))))
        return tuple(out)

    def _note(self, severity: int, text: str) -> None:
        self.status_texts.append((severity, text))

    def _refuse(self, result: int, reason: str) -> CommandResult:
        self._note(mavlink.MAV_SEVERITY_WARNING, reason)
        return CommandResult(result, reason)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.airborne = False
        self._thrust_u = 0.0
        self._takeoff_target_z = None
        self._att_echo = None
        self._pos_echo = None
        self._apply_motor_efficiency()
        self.mode = self._mode_after_disarm()
        self._note(mavlink.MAV_SEVERITY_INFO, why)

    def _start_flying(self) -> None:
        self.airborne = True
        self._landed_since = None
        self._pos_ctrl.reset()

    def _hold_here(self) -> None:
        m = self.measurement
        self._target = m.position_m
        self._ref_z = m.position_m[2]
        self._ref_vz = 0.0
        self._target_yaw = yaw_of(m.attitude_q)

    def motors_held(self) -> bool:
        """The motors are held stopped whatever is commanded (ArduPilot's arming delay)."""
        return False

    def _position_control(self, meas) -> None:
        if self.motors_held():  # a take-off starts when the motors may run
            self._pos_ctrl.reset()
            self._rate_cmd, self._att_cmd, self._thrust_u = ZERO3, None, 0.0
            return
        dt = OUTER_EVERY * PLANT_DT_S
        if self._ref_vz > 0.0 and self.mode in (Mode.LAND, Mode.RTL):
            self._ref_vz = self.descent_speed_m_s(-meas.position_m[2])
        z = self._ref_z + self._ref_vz * dt
        vz = self._ref_vz
        if self._takeoff_target_z is not None and z <= self._takeoff_target_z:
            z, vz = self._takeoff_target_z, 0.0
        if self.mode is Mode.LAND:
            z = min(z, 1.0)  # bound the reference 1 m below ground: bounded wind-up
        self._ref_z = z
        position = (self._target[0], self._target[1], z)
        velocity = (0.0, 0.0, vz)
        sp = self._pos_ctrl.update(meas.position_m, meas.velocity_m_s, position, velocity,
                                   ZERO3, self._target_yaw, 0.0, dt)
        rates = self._fly_attitude(sp, meas)
        self._att_echo = AttitudeTargetEcho(self.t_s, sp.attitude_q, rates, sp.thrust, 0)
        self._pos_echo = PositionTargetEcho(self.t_s, 0, position, velocity, ZERO3,
                                            self._target_yaw, 0.0)

    def _position_target_control(self, meas) -> None:
        sp = self._position_sp
        assert sp is not None
        p = sp.position_m if sp.position_m is not None else meas.position_m
        if not self.airborne and (p[2] < -0.2 or sp.velocity_m_s[2] < -0.1):
            self._start_flying()  # a target above the ground takes off
        if not self.airborne:
            return
        yaw = self._target_yaw if sp.yaw_rad is None else sp.yaw_rad
        att = self._pos_ctrl.update(meas.position_m, meas.velocity_m_s, p, sp.velocity_m_s,
                                    sp.acceleration_m_s2, yaw, sp.yaw_rate_rad_s,
                                    OUTER_EVERY * PLANT_DT_S)
        rates = self._fly_attitude(att, meas)
        self._att_echo = AttitudeTargetEcho(self.t_s, att.attitude_q, rates, att.thrust, 0)

    # -- faults --------------------------------------------------------------------------

    def schedule_fault(self, event: FaultEvent) -> None:
        """Add a fault; it starts and ends in simulated time, each transition logged in
        ``fault_log`` and as a STATUSTEXT. A window already in the past starts and ends
        at once. A gust goes into the wind field now (it is zero outside its window)."""
        if not isinstance(event, FaultEvent):
            raise TypeError(f"schedule_fault needs a FaultEvent, got {event!r}")
        self._faults.append(event)
        self._fault_pending.append(event)
        if event.kind is FaultKind.GUST:
            cfg = self.wind.config
            gust = GustEvent(event.start_s, event.duration_s, event.vector)
            self.wind.config = dataclasses.replace(cfg, events=(*cfg.events, gust))
        self._update_faults()

    def _update_faults(self) -> None:
        """Start and end the faults whose window edge has come (half a step of slack)."""
        t = self.t_s + _HALF_STEP_S
        changed = False
        for ev in [e for e in self._fault_pending if e.start_s <= t]:
            self._fault_pending.remove(ev)
            self._active_faults.append(ev)
            self._log_fault("start", ev)
            changed = True
        for ev in [e for e in self._active_faults if e.end_s <= t]:
            self._active_faults.remove(ev)
            self._log_fault("end", ev)
            changed = True
        if changed:
            active = self._active_faults
            self._telemetry_suppressed = any(
                e.kind is FaultKind.TELEMETRY_DROPOUT for e in active)
            spikes = {name: [0.0, 0.0, 0.0] for name in ("position", "velocity", "gyro")}
            any_spike = False
            eff = [1.0, 1.0, 1.0, 1.0]
            for e in active:
                if e.kind is FaultKind.SENSOR_SPIKE:
                    any_spike = True
                    acc = spikes[e.sensor]
                    for i in range(3):
                        acc[i] += e.vector[i]
                elif e.kind is FaultKind.MOTOR:
                    eff[e.motor - 1] = min(eff[e.motor - 1], e.efficiency)
            self._spike = (tuple(spikes["position"]), tuple(spikes["velocity"]),
                           tuple(spikes["gyro"])) if any_spike else None
            self._fault_efficiency = (eff[0], eff[1], eff[2], eff[3])
            self._apply_motor_efficiency()
        edges = [e.start_s for e in self._fault_pending] + [e.end_s for e in self._active_faults]
        self._next_fault_s = min(edges, default=math.inf)

    def _log_fault(self, phase: str, event: FaultEvent) -> None:
        text = f"Fault {phase}: {event.describe()}"
        self.fault_log.append(FaultLogEntry(self.t_s, phase, event, text))
        self._note(mavlink.MAV_SEVERITY_WARNING if phase == "start"
                   else mavlink.MAV_SEVERITY_NOTICE, text)

    def _spiked(self, m: Measurement) -> Measurement:
        assert self._spike is not None
        dp, dv, dw = self._spike
        p, v, w = m.position_m, m.velocity_m_s, m.gyro_rad_s
        return dataclasses.replace(
            m, position_m=(p[0] + dp[0], p[1] + dp[1], p[2] + dp[2]),
            velocity_m_s=(v[0] + dv[0], v[1] + dv[1], v[2] + dv[2]),
            gyro_rad_s=(w[0] + dw[0], w[1] + dw[1], w[2] + dw[2]), outlier=True)

    def _apply_motor_efficiency(self) -> None:
        """The plant's per-motor efficiency: the motor faults while armed; disarmed, 0
        once the rotors have spun down to the plant's idle clamp.

        Disarmed, the rotors are commanded 0; the plant clamps commands to
        ``rotor_speed_min_rad_s`` (its idle, as armed PX4/ArduPilot spin), so the motor
        model spins them down with its time constant and then would idle forever. A
        stopped rotor makes no thrust or torque: efficiency 0 gives exactly that without
        editing the physics (the reported rotor speed stays at the idle clamp).
        """
        if self.armed:
            self._spun_down = False
            eff = self._fault_efficiency
        else:
            r_idle = self.vehicle.rotor_speed_min_rad_s * SPUN_DOWN_FRACTION
            self._spun_down = all(r <= r_idle for r in self.plant.rotor_speeds_rad_s)
            eff = (0.0, 0.0, 0.0, 0.0) if self._spun_down else self._fault_efficiency
        if eff != self.plant.motor_efficiency:
            self.plant.motor_efficiency = eff

    def _supervise(self) -> None:
        t = self.t_s
        meas = self.measurement
        self._supervise_setpoints(t)
        if not self.armed:
            return
        # Takeoff complete -> hold (PX4 AUTO.LOITER, ArduPilot stays GUIDED).
        if self.mode is Mode.TAKEOFF and self._takeoff_target_z is not None \
                and self._ref_z <= self._takeoff_target_z \
                and abs(meas.position_m[2] - self._takeoff_target_z) <= TAKEOFF_DONE_M:
            self._ref_z = self._takeoff_target_z
            self._takeoff_target_z = None
            self._ref_vz = 0.0
            self.mode = self._mode_after_takeoff()
            self._note(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")
        # RTL: over home -> descend.
        if self.mode is Mode.RTL and self._ref_vz == 0.0 and math.hypot(
                meas.position_m[0], meas.position_m[1]) < RTL_ARRIVED_M:
            self._ref_vz = self.land_speed_m_s
        # Land detector (ground contact, not climbing) -> auto-disarm.
        descending = self.mode in (Mode.LAND, Mode.RTL) and self._ref_vz > 0.0
        if self.plant.on_ground and (descending or not self.airborne):
            if self._landed_since is None:
                self._landed_since = t
                if self.airborne:
                    self.airborne = False
                    self._note(mavlink.MAV_SEVERITY_INFO, "Landing detected")
            wait = self.land_disarm_s if descending else 10.0  # COM_DISARM_PRFLT
            if 0.0 < wait <= t - self._landed_since:
                self._disarm("Disarmed: landed")
        elif self.airborne:
            self._landed_since = None


def yaw_of(q: tuple[float, float, float, float]) -> float:
    qw, qx, qy, qz = q
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
