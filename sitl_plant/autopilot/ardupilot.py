"""ArduPilot Copter's rules: parameters, mode numbers, GUIDED's SET_ATTITUDE_TARGET
(body rates, climb-rate or thrust meaning of the thrust field, GUID_TIMEOUT).

Followed from ArduPilot's code (``ArduCopter/mode.h`` mode numbers,
``ArduCopter/GCS_MAVLink_Copter.cpp`` SET_ATTITUDE_TARGET handling, ``mode_guided.cpp``
timeouts and takeoff), as cited in ``../shared/PROTOCOL_NOTES.md``; the rate path
``AC_AttitudeControl.cpp`` / ``AC_AttitudeControl_Multi.cpp`` / ``AC_PID.cpp``; the mixer
``AP_Motors/AP_MotorsMatrix.cpp`` (``output_armed_stabilizing``, quad X factors); the
reference it is checked against is real ArduCopter SITL (``../shared/ardupilot-sitl/``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.control.rotation import q_body_z, q_conj, q_mul, q_normalize, q_rotate_inv
from offboard.mavlink.dialect import APM_MODES, Flavor, Mode
from offboard.types import ZERO3, Quat, Vec3
from sitl_plant.autopilot.base import (
    ATTITUDE_IGNORE,
    NAN4,
    OUTER_EVERY,
    PLANT_DT_S,
    RATES_IGNORE,
    RESULT_DENIED,
    RESULT_FAILED,
    RESULT_UNSUPPORTED,
    THRUST_IGNORE,
    AttitudeTargetEcho,
    Autopilot,
    CommandResult,
    ParamSpec,
    yaw_of,
)
from sitl_plant.autopilot.px4_control import AttitudeSetpoint
from sitl_plant.physics import Measurement, VehicleParams

GRAVITY_MSS = 9.80665  # AP_Math/definitions.h
SPEED_UP_M_S = 2.5  # WPNAV_SPEED_UP default 250 cm/s
SPEED_DN_M_S = 1.5  # WPNAV_SPEED_DN default 150 cm/s
UNIT_Q_TOL = 1e-3
"""``Quaternion::is_unit_length``: ``|q.q - 1| < 1e-3``; GUIDED drops a
SET_ATTITUDE_TARGET whose used quaternion fails it (``GCS_MAVLink_Copter.cpp``)."""

_MODES: dict[Mode, int] = dict(APM_MODES)
_BY_NUMBER = {v: k for k, v in _MODES.items()}
CDEG = math.radians(0.01)  # centidegrees -> rad
ACCEL_RP_CONTROLLER_MIN = math.radians(40.0)  # AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS
ACCEL_RP_CONTROLLER_MAX = math.radians(720.0)
ACCEL_Y_CONTROLLER_MIN = math.radians(10.0)  # AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS
ACCEL_Y_CONTROLLER_MAX = math.radians(120.0)
ARMING_DELAY_S = 2.0
"""ArduCopter's ARMING_DELAY_SEC: the motors stay stopped this long after arming, whatever
is commanded (measured on SITL: outputs at 1000 us for 2.0 s with thrust 0.5 in GUIDED)."""


@dataclass(frozen=True, slots=True)
class Startup:
    """ArduPilot's boot and EKF start-up, in simulated seconds from power-on. Measured on
    ArduCopter SITL (``../shared/ardupilot-sitl/``, V4.7.0-dev, speedup 1): "ArduPilot
    Ready" at 2.5 s (HEARTBEAT MAV_STATE_BOOT before), GPS 3-D fix at 10.1 s, EKF origin
    (GPS_GLOBAL_ORIGIN, HOME_POSITION) at 20.0 s, "EKF3 IMU0 is using GPS" and the first
    LOCAL_POSITION_NED at 41.7 s, the SYS_STATUS pre-arm bit healthy at 42.5 s; arming
    ("Arm: Need Position Estimate", MAV_RESULT_FAILED) refused before. :meth:`scaled`
    keeps these proportions for a shorter start (tests)."""

    boot_s: float = 2.5
    gps_fix_s: float = 10.1
    origin_s: float = 20.0
    position_s: float = 41.7

    @classmethod
    def scaled(cls, position_s: float) -> Startup:
        """The measured schedule compressed so the position estimate arrives at
        ``position_s`` (boot kept at most 2.5 s)."""
        m = cls()
        k = position_s / m.position_s
        return cls(min(m.boot_s, 0.06 * position_s), m.gps_fix_s * k, m.origin_s * k,
                   position_s)


FAST_STARTUP = Startup.scaled(0.5)
"""The default for in-process use (lockstep tests): position after 0.5 s, as the PX4
flavour; ``sitl-plant --flavor ardupilot`` defaults to the measured :class:`Startup`."""


RATE_PID_DEFAULTS = {  # (P, I, D, IMAX, FLTT, FLTD) as ArduCopter SITL reports them
    "RLL": (0.135, 0.135, 0.0036, 0.5, 20.0, 20.0),
    "PIT": (0.135, 0.135, 0.0036, 0.5, 20.0, 20.0),
    "YAW": (0.3, 0.02, 0.0, 0.5, 20.0, 20.0),
}


# AP_MotorsMatrix::setup_quad_matrix, MOTOR_FRAME_TYPE_X: motors at 45, -135, -45, 135 deg
# (CCW, CCW, CW, CW: the plant's order), roll factor cos(angle + 90), pitch cos(angle),
# yaw +-1, then normalise_rpy_factors to a largest magnitude of 0.5 per axis.
ROLL_FACTOR = (-0.5, 0.5, 0.5, -0.5)
PITCH_FACTOR = (0.5, -0.5, 0.5, -0.5)
YAW_FACTOR = (0.5, 0.5, -0.5, -0.5)


@dataclass(frozen=True, slots=True)
class MotorLimits:
    """``AP_Motors::limit``: what the mixer could not give this loop (the rate PIDs' I
    term only shrinks on a limited axis)."""

    roll: bool = False
    pitch: bool = False
    yaw: bool = False
    throttle_lower: bool = False
    throttle_upper: bool = False


NO_LIMITS = MotorLimits()


def output_armed_stabilizing(roll: float, pitch: float, yaw: float, throttle: float,
                             throttle_avg_max: float, yaw_headroom: float,
                             throttle_thrust_max: float = 1.0
                             ) -> tuple[tuple[float, ...], MotorLimits]:
    """``AP_MotorsMatrix::output_armed_stabilizing`` (no lost-motor thrust boost; the
    battery and air-density compensation gain 1): roll, pitch, yaw (-1..1) and throttle
    (0..1) to each motor's linear thrust (0..1; ``thr_lin.thrust_to_actuator`` applies
    MOT_THST_EXPO after it).

    Yaw gets the room left at the best throttle for roll and pitch (``min(0.5,
    throttle_avg_max)``), but at least ``yaw_headroom`` (MOT_YAW_HEADROOM / 1000); when
    roll, pitch and yaw span more than the full range they are scaled together to fit;
    throttle is then raised no higher than needed to keep the lowest motor at 0, and
    lowered below the demand when the highest motor would pass 1 (attitude before
    thrust)."""
    throttle_lower = throttle_upper = limit_yaw = False
    if throttle <= 0.0:
        throttle, throttle_lower = 0.0, True
    if throttle >= throttle_thrust_max:
        throttle, throttle_upper = throttle_thrust_max, True
    throttle_avg_max = min(max(throttle_avg_max, throttle), throttle_thrust_max)
    best_rpy = min(0.5, throttle_avg_max)
    rp = [roll * ROLL_FACTOR[i] + pitch * PITCH_FACTOR[i] for i in range(4)]
    yaw_allowed = 1.0
    for i in range(4):
        at_best = best_rpy + rp[i]
        room = 1.0 - at_best if yaw * YAW_FACTOR[i] > 0.0 else at_best
        yaw_allowed = min(yaw_allowed, max(room, 0.0) / abs(YAW_FACTOR[i]))
    yaw_allowed = max(yaw_allowed, yaw_headroom)
    if abs(yaw) > yaw_allowed:
        yaw = max(-yaw_allowed, min(yaw_allowed, yaw))
        limit_yaw = True
    rpy = [rp[i] + yaw * YAW_FACTOR[i] for i in range(4)]
    rpy_low = min(1.0, *rpy)
    rpy_high = max(-1.0, *rpy)
    rpy_scale = 1.0
    if rpy_high - rpy_low > 1.0:
        rpy_scale = 1.0 / (rpy_high - rpy_low)
    if throttle_avg_max + rpy_low < 0.0:
        rpy_scale = min(rpy_scale, -throttle_avg_max / rpy_low)
    rpy_high *= rpy_scale
    rpy_low *= rpy_scale
    best_rpy = -rpy_low
    thr_adj = throttle - best_rpy
    limit_rp = False
    if rpy_scale < 1.0:  # the whole range is used by roll, pitch and yaw
        limit_rp = limit_yaw = True
        if thr_adj > 0.0:
            throttle_upper = True
        thr_adj = 0.0
    elif thr_adj < 0.0:  # throttle cannot be reduced to the demand
        thr_adj = 0.0
    elif thr_adj > 1.0 - (best_rpy + rpy_high):  # nor increased to it
        thr_adj = 1.0 - (best_rpy + rpy_high)
        throttle_upper = True
    base = best_rpy + thr_adj
    return (tuple(base + rpy_scale * x for x in rpy),
            MotorLimits(limit_rp, limit_rp, limit_yaw, throttle_lower, throttle_upper))


class RateController:
    """ArduPilot's body-rate path (``AC_AttitudeControl::input_rate_bf_roll_pitch_yaw``,
    ``attitude_controller_run_quat``, ``AC_AttitudeControl_Multi::rate_controller_run``)
    at the plant's 1 kHz (ArduCopter runs it at 400 Hz):

    0. an attitude command (GUIDED's attitude target, its time-out's level attitude)
       becomes a rate command first, ``input_quaternion`` / ``input_shaping_angle``:
       ``sqrt_controller(angle from the attitude target, 1 / ATC_INPUT_TC, accel max)``
       plus the feed-forward rates;
    1. input shaping: each axis' rate target moves towards the command by at most
       ``ATC_ACCEL_*_MAX`` dt (a pure slew limit, as with the default time constant 0;
       0 = no limit) and is clamped to ``ATC_RATE_*_MAX`` (0 = none);
    2. the shaped rate is integrated into an attitude target, and the attitude error
       adds ``sqrt_controller(error, ATC_ANG_*_P, clamp(ACCEL/2, ...))``: rate commands are
       flown with attitude hold;
    3. rate PIDs (``ATC_RAT_*_P/I/D/IMAX``, target and derivative low-passed at
       ``ATC_RAT_*_FLTT``/``FLTD``; the I term held on an axis the mixer limited),
       output nominally -1..1 per axis (not clamped: the mixer scales what does not fit),
       which :func:`output_armed_stabilizing` turns into motor thrust with its factors
       (+-0.5 per motor): unsaturated, roll/pitch torque ``out * 2 a T_motor`` (``a`` the
       roll/pitch lever), yaw ``out * 2 c_r T_motor``.
    """

    def __init__(self, vehicle: VehicleParams) -> None:
        self.reset()

    def reset(self, attitude_q: Quat = (1.0, 0.0, 0.0, 0.0)) -> None:
        self.limits = NO_LIMITS  # the mixer's, from the previous loop
        self.rate_target: list[float] = [0.0, 0.0, 0.0]
        self.q_target = attitude_q
        self._integ = [0.0, 0.0, 0.0]
        self._tgt_f = [0.0, 0.0, 0.0]
        self._err_prev = [0.0, 0.0, 0.0]
        self._d_f = [0.0, 0.0, 0.0]

    def update(self, cmd: Vec3, meas: Measurement, params: dict[str, float],
               dt: float, q_desired: Quat | None = None) -> Vec3:
        """Roll, pitch, yaw outputs (the mixer's inputs, nominally -1..1; the class
        docstring gives their torque while no motor saturates) for the body-rate command
        ``cmd`` [rad/s]; with ``q_desired`` (body FRD -> NED) an attitude command with
        ``cmd`` as its feed-forward (``input_quaternion``)."""
        accel = (params["ATC_ACCEL_R_MAX"] * CDEG, params["ATC_ACCEL_P_MAX"] * CDEG,
                 params["ATC_ACCEL_Y_MAX"] * CDEG)
        rmax = (params["ATC_RATE_R_MAX"], params["ATC_RATE_P_MAX"], params["ATC_RATE_Y_MAX"])
        if q_desired is not None:
            # input_quaternion -> input_shaping_angle: the angle from the attitude target
            # to the desired attitude becomes a rate by sqrt_controller(error, 1 /
            # ATC_INPUT_TC, accel max), plus the feed-forward; then shaped as any rate.
            err = _rotation_vector(q_mul(q_conj(self.q_target), q_desired))
            p_in = 1.0 / max(params["ATC_INPUT_TC"], 0.01)
            cmd = tuple(cmd[i] + sqrt_controller(err[i], p_in, accel[i], dt) for i in range(3))
        w_t = self.rate_target
        for i in range(3):
            c = cmd[i]
            if rmax[i] > 0.0:
                lim = math.radians(rmax[i])
                c = max(-lim, min(lim, c))
            if accel[i] > 0.0:
                step = accel[i] * dt
                c = w_t[i] + max(-step, min(step, c - w_t[i]))
            w_t[i] = c
        # Attitude target integrated with the shaped rates (body frame), then held.
        qt = q_mul(self.q_target, _q_exp(w_t, dt))
        self.q_target = q_normalize(qt)
        qw, qx, qy, qz = q_mul(q_conj(meas.attitude_q), self.q_target)
        sgn = 2.0 if qw >= 0.0 else -2.0
        err = (sgn * qx, sgn * qy, sgn * qz)  # small-angle rotation vector, body frame
        ang_p = (params["ATC_ANG_RLL_P"], params["ATC_ANG_PIT_P"], params["ATC_ANG_YAW_P"])
        rate_sp = []
        for i in range(3):
            lo, hi = ((ACCEL_Y_CONTROLLER_MIN, ACCEL_Y_CONTROLLER_MAX) if i == 2
                      else (ACCEL_RP_CONTROLLER_MIN, ACCEL_RP_CONTROLLER_MAX))
            a_lim = min(hi, max(lo, 0.5 * accel[i])) if accel[i] > 0.0 else 0.0
            rate_sp.append(w_t[i] + sqrt_controller(err[i], ang_p[i], a_lim, dt))
        # Rate PIDs (AC_PID::update_all): filtered target, derivative on the error.
        limits = self.limits
        limited = (limits.roll, limits.pitch, limits.yaw)
        out = []
        for i, axis in enumerate(("RLL", "PIT", "YAW")):
            kp, ki, kd = (params[f"ATC_RAT_{axis}_P"], params[f"ATC_RAT_{axis}_I"],
                          params[f"ATC_RAT_{axis}_D"])
            imax = params[f"ATC_RAT_{axis}_IMAX"]
            a_t = _lpf_alpha(params[f"ATC_RAT_{axis}_FLTT"], dt)
            a_d = _lpf_alpha(params[f"ATC_RAT_{axis}_FLTD"], dt)
            self._tgt_f[i] += a_t * (rate_sp[i] - self._tgt_f[i])
            e = self._tgt_f[i] - meas.gyro_rad_s[i]
            self._d_f[i] += a_d * ((e - self._err_prev[i]) / dt - self._d_f[i])
            self._err_prev[i] = e
            # AC_PID::update_i: on an axis the mixer limited, the I term may only shrink
            integ = self._integ[i]
            if not limited[i] or integ * e < 0.0:
                self._integ[i] = max(-imax, min(imax, integ + ki * e * dt))
            out.append(kp * e + self._integ[i] + kd * self._d_f[i])
        return (out[0], out[1], out[2])


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """``AP_Math/control.cpp`` ``sqrt_controller``: P near zero, the square root of the
    distance beyond ``second_ord_lim / p^2``, and never more than ``|error| / dt``.
    (The companion has its own copy of this law; the plant keeps ArduPilot's.)"""
    if second_ord_lim <= 0.0 or p == 0.0:
        correction = error * p
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            correction = math.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
        elif error < -linear_dist:
            correction = -math.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
        else:
            correction = error * p
    if dt > 0.0:
        bound = abs(error) / dt
        correction = max(-bound, min(bound, correction))
    return correction


def _lpf_alpha(cutoff_hz: float, dt: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (dt + rc)


def _rotation_vector(q: Quat) -> Vec3:
    """The rotation vector [rad] (axis times angle, the short way) of a unit quaternion:
    ``Quaternion::to_axis_angle``."""
    w, x, y, z = q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(n, w) / n
    return (k * x, k * y, k * z)


def _q_exp(w: list[float], dt: float) -> Quat:
    """The rotation of body rates ``w`` [rad/s] over ``dt`` as a quaternion."""
    rx, ry, rz = w[0] * dt, w[1] * dt, w[2] * dt
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    k = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), k * rx, k * ry, k * rz)


@dataclass(frozen=True, slots=True)
class GuidedSetpoint:
    """ArduPilot GUIDED angle/rate target: body rates and a climb rate [m/s, up] or a
    normalized thrust (GUID_OPTIONS bit 3)."""

    body_rates_rad_s: Vec3
    climb_rate_m_s: float
    thrust_normalized: float | None
    t_s: float
    attitude_q: Quat | None = None  # body FRD -> NED, unit; rates are feed-forward then
    type_mask: int = ATTITUDE_IGNORE
    thrust_field: float = math.nan  # the message's thrust field as received



class ArduPilotAutopilot(Autopilot):
    """ArduPilot Copter (4.5-4.7 GUIDED); OFFBOARD here is GUIDED."""

    flavor = Flavor.ARDUPILOT
    initial_mode = Mode.MANUAL
    land_disarm_s = 1.0  # the land detector's disarm delay
    # GCS_MAVLINK::update_send runs in the 400 Hz main loop (SCHED_LOOP_RATE); messages
    # of equal interval share a deferred-message bucket, rescheduled last_sent += interval
    # (so 250 Hz comes as 5/5/2.5/5/2.5 ms); a bucket goes out in ap_message order
    # (libraries/GCS_MAVLink/ap_message.h). Measured on ArduCopter SITL at 250 Hz:
    # ATTITUDE_QUATERNION, LOCAL_POSITION_NED, HIGHRES_IMU of one tick, stamped alike.
    telemetry_tick_s = 0.0025
    telemetry_shared_phase = True
    telemetry_send_order = (
        "HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "SYS_STATUS",
        "VFR_HUD", "GPS_RAW_INT", "SYSTEM_TIME", "EKF_STATUS_REPORT", "LOCAL_POSITION_NED",
        "HIGHRES_IMU", "POSITION_TARGET_LOCAL_NED", "ATTITUDE_TARGET", "BATTERY_STATUS",
        "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "EXTENDED_SYS_STATE")

    def __init__(self, vehicle: VehicleParams, cfg, seed: int = 0, sensors=None, wind=None,
                 startup: Startup = FAST_STARTUP) -> None:
        self.startup = startup
        self.rate_controller = RateController(vehicle)
        self._booted = False
        self._origin_announced = False
        self._position_announced = False
        super().__init__(vehicle, cfg, seed, sensors, wind)

    # -- start-up (Startup) -----------------------------------------------------------

    @property
    def booting(self) -> bool:
        return self.t_s < self.startup.boot_s

    @property
    def position_valid(self) -> bool:
        return self.t_s >= self.startup.position_s

    @property
    def origin_valid(self) -> bool:
        return self.t_s >= self.startup.origin_s

    @property
    def gps_fix_type(self) -> int:
        return (mavlink.GPS_FIX_TYPE_RTK_FIXED  # what SITL reports
                if self.t_s >= self.startup.gps_fix_s else mavlink.GPS_FIX_TYPE_NO_GPS)

    estimator_message = "EKF_STATUS_REPORT"

    @property
    def estimator_flags(self) -> int:
        """EKF_STATUS_REPORT flags as ArduCopter SITL reported them: 1024 (uninitialized)
        before boot, 167 (attitude, velocities, vertical position, constant-position mode)
        until the position estimate, then 831 (adds relative/absolute horizontal
        position and their predictions)."""
        if self.booting:
            return mavlink.EKF_UNINITIALIZED
        return 831 if self.position_valid else 167

    @classmethod
    def param_specs(cls, vehicle: VehicleParams) -> dict[str, ParamSpec]:
        # MOT_THST_HOVER defaults to the vehicle's true value, as if MOT_HOVER_LEARN had
        # converged.
        hover = round(vehicle.hover_thrust_linear, 4)
        return {
            "MOT_THST_HOVER": ParamSpec(hover, 0.2, 0.8, False, "hover thrust, normalized"),
            "MOT_THST_EXPO": ParamSpec(vehicle.thrust_curve_factor, -1.0, 1.0, False,
                                       "thrust curve expo"),
            "GUID_OPTIONS": ParamSpec(0, 0, 1023, True, "guided options bitmask"),
            "GUID_TIMEOUT": ParamSpec(3.0, 0.1, 5.0, False, "guided setpoint timeout in s"),
            "ANGLE_MAX": ParamSpec(3000, 1000, 8000, True, "max lean angle in centidegrees"),
            # mode_land.cpp: the descent below LAND_ALT_LOW, which is all of a landing here
            "LAND_SPEED": ParamSpec(50, 30, 200, True, "landing descent rate, cm/s"),
            # AC_AttitudeControl: defaults as ArduCopter SITL reports them (4.7.0-dev).
            "ATC_ANGLE_BOOST": ParamSpec(1, 0, 1, True, "angle boost: thrust / cos(tilt)"),
            "ATC_ACCEL_R_MAX": ParamSpec(110000, 0, 180000, False,
                                         "roll rate-target accel limit, cdeg/s^2 (0 none)"),
            "ATC_ACCEL_P_MAX": ParamSpec(110000, 0, 180000, False,
                                         "pitch rate-target accel limit, cdeg/s^2 (0 none)"),
            "ATC_ACCEL_Y_MAX": ParamSpec(27000, 0, 72000, False,
                                         "yaw rate-target accel limit, cdeg/s^2 (0 none)"),
            "ATC_RATE_R_MAX": ParamSpec(0, 0, 1080, False, "roll rate limit, deg/s (0 none)"),
            "ATC_RATE_P_MAX": ParamSpec(0, 0, 1080, False, "pitch rate limit, deg/s (0 none)"),
            "ATC_RATE_Y_MAX": ParamSpec(0, 0, 1080, False, "yaw rate limit, deg/s (0 none)"),
            "ATC_INPUT_TC": ParamSpec(0.15, 0.0, 1.0, False, "attitude input time constant"),
            "ATC_ANG_RLL_P": ParamSpec(4.5, 3.0, 12.0, False, "roll angle P"),
            "ATC_ANG_PIT_P": ParamSpec(4.5, 3.0, 12.0, False, "pitch angle P"),
            "ATC_ANG_YAW_P": ParamSpec(4.5, 3.0, 12.0, False, "yaw angle P"),
            **{f"ATC_RAT_{axis}_{k}": ParamSpec(v, 0.0, hi, False, f"{axis} rate PID {k}")
               for axis, gains in RATE_PID_DEFAULTS.items()
               for (k, hi), v in zip((("P", 2.0), ("I", 2.0), ("D", 0.1), ("IMAX", 1.0),
                                      ("FLTT", 100.0), ("FLTD", 100.0)), gains, strict=True)},
            # AP_MotorsMatrix / AC_AttitudeControl_Multi: the mixer's priorities
            "MOT_YAW_HEADROOM": ParamSpec(200, 0, 1000, True,
                                          "yaw headroom the mixer keeps, in 1/1000"),
            "ATC_THR_MIX_MAX": ParamSpec(0.5, 0.5, 0.9, False,
                                         "throttle vs attitude priority in flight"),
        }

    @property
    def land_speed_m_s(self) -> float:
        return self.params["LAND_SPEED"] / 100.0

    @property
    def custom_mode(self) -> int:
        mode = Mode.OFFBOARD if self.mode is Mode.TAKEOFF else self.mode
        if mode is Mode.POSCTL:
            mode = Mode.HOLD
        return _MODES[mode]

    def set_custom_mode(self, custom_mode: int) -> CommandResult:
        mode = _BY_NUMBER.get(custom_mode)
        if mode is None:
            return self._refuse(RESULT_UNSUPPORTED, f"mode {custom_mode:#x} not supported")
        return self.set_mode(mode)

    def _custom_mode_of_command(self, params: tuple[float, ...]) -> int:
        return int(params[1])

    def set_attitude_target(self, type_mask: int, rates: Vec3, thrust: float,
                            q: Quat | None = None) -> bool:
        """ArduPilot Copter GUIDED (GCS_MAVLink_Copter.cpp, rates since 4.2, PR 18833).

        Only in GUIDED; the thrust field cannot be ignored (bit 64); body rates are used
        when all three are given, a mix re-initialises guided (position hold); with the
        attitude ignored (bit 128) the rates drive it, with the attitude used ``q`` must
        be unit length (``|q.q - 1| < 1e-3``, else the message is dropped) and the rates
        are its feed-forward (``set_angle``). The thrust field is a climb rate (0.5
        hold, 1 climb at WPNAV_SPEED_UP, 0 descend at WPNAV_SPEED_DN) unless
        GUID_OPTIONS bit 3 (8) makes it thrust.
        """
        use_att = not type_mask & ATTITUDE_IGNORE
        if self.mode is not Mode.OFFBOARD or type_mask & THRUST_IGNORE or (use_att and q is None):
            return False
        if not all(math.isfinite(v) for v in (*rates, thrust, *(q if use_att else ()))):
            return False
        q_d: Quat | None = None
        if use_att:
            if abs(sum(c * c for c in q) - 1.0) >= UNIT_Q_TOL:
                self._note(mavlink.MAV_SEVERITY_WARNING,
                           "Guided: attitude quaternion not unit length, ignored")
                return False
            q_d = q_normalize(tuple(float(c) for c in q))
        ignored = type_mask & RATES_IGNORE
        if ignored and ignored != RATES_IGNORE:
            self._attitude_sp = None
            self._hold_here()
            return False
        if ignored == RATES_IGNORE:
            rates = ZERO3
        use_thrust = bool(int(self.params["GUID_OPTIONS"]) & 8)
        if use_thrust:
            climb, u = 0.0, min(1.0, max(0.0, thrust))
        else:
            c = min(1.0, max(0.0, thrust))
            climb = (c - 0.5) * 2.0 * (SPEED_UP_M_S if c > 0.5 else SPEED_DN_M_S)
            u = None
        if not self.airborne and self.armed and (climb > 0.0 or (u is not None and u > 0.0)):
            self._start_flying()  # a positive thrust or climb rate triggers takeoff
            self._climb_int = 0.0
        self._attitude_sp = GuidedSetpoint(rates, climb, u, self.t_s, q_d, type_mask,
                                         float(thrust))
        self._position_sp = None
        self._pos_echo = None
        return True


    def _attitude_control(self, step: int, meas: Measurement) -> None:
        if step % OUTER_EVERY:
            return
        if self.motors_held():
            self._climb_int = 0.0  # nothing flies yet: no climb-rate wind-up
            self.rate_controller.reset(meas.attitude_q)
        sp = self._attitude_sp
        dt = OUTER_EVERY * PLANT_DT_S
        if self.t_s - sp.t_s > self.params["GUID_TIMEOUT"]:
            # Time-out (mode_guided.cpp): input_euler_angle_roll_pitch_euler_rate_yaw(0, 0,
            # 0): roll and pitch level, the yaw target held; climb rate zero.
            yaw = yaw_of(self.rate_controller.q_target)
            q_level = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
            self._rate_cmd, self._att_cmd = ZERO3, q_level
            climb, u = 0.0, None
            self._att_echo = AttitudeTargetEcho(self.t_s, q_level, ZERO3, 0.5, 0)
        elif sp.attitude_q is not None:
            # set_angle -> AC_AttitudeControl::input_quaternion with the rates as its
            # feed-forward (RateController.update).
            self._rate_cmd, self._att_cmd = sp.body_rates_rad_s, sp.attitude_q
            climb, u = sp.climb_rate_m_s, sp.thrust_normalized
            self._att_echo = AttitudeTargetEcho(sp.t_s, sp.attitude_q, sp.body_rates_rad_s,
                                                sp.thrust_field, sp.type_mask)
        else:
            self._rate_cmd, self._att_cmd = sp.body_rates_rad_s, None
            climb, u = sp.climb_rate_m_s, sp.thrust_normalized
            self._att_echo = AttitudeTargetEcho(sp.t_s, NAN4, sp.body_rates_rad_s,
                                                sp.thrust_field, sp.type_mask)
        if u is None:
            # Vertical velocity PI (NED, down positive) -> collective thrust, linear and
            # scaled by MOT_THST_HOVER (a stand-in for AC_PosControl's z loop, with the
            # plant's position law's vertical gains).
            g = self._pos_ctrl.g
            e = -climb - meas.velocity_m_s[2]
            self._climb_int = min(GRAVITY_MSS, max(-GRAVITY_MSS, self._climb_int
                                                   + g.vel_i[2] * e * dt))
            a_down = g.vel_p[2] * e + self._climb_int
            r33 = max(0.3, q_body_z(meas.attitude_q)[2])
            u = self.params["MOT_THST_HOVER"] * (GRAVITY_MSS - a_down) / (GRAVITY_MSS * r33)
        else:  # set_throttle_out(thrust, apply_angle_boost = true): mode_guided.cpp
            u = min(1.0, u * self.angle_boost(meas))
        self._thrust_u = u


    # -- inner loop (RateController), start-up rules --------------------------------------

    no_position_result = RESULT_FAILED  # ArduPilot's answer to an arm its checks refuse
    no_position_text = "Arm: Need Position Estimate"

    def _rate_control(self, meas: Measurement) -> Vec3:
        return self.rate_controller.update(self._rate_cmd, meas, self.params, PLANT_DT_S,
                                           self._att_cmd)

    def _mix(self, thrust: float, control: Vec3) -> tuple[float, ...]:
        # AC_AttitudeControl_Multi::get_throttle_avg_max: how far the mixer may raise the
        # average throttle for roll and pitch, towards hover by ATC_THR_MIX_MAX (the mix
        # ArduCopter's update_throttle_mix sets in flight with no descent demanded)
        mix = self.params["ATC_THR_MIX_MAX"]
        avg_max = max(thrust, thrust * max(0.0, 1.0 - mix) + self.params["MOT_THST_HOVER"] * mix)
        motors, limits = output_armed_stabilizing(
            control[0], control[1], control[2], thrust, avg_max,
            self.params["MOT_YAW_HEADROOM"] * 0.001)
        self.rate_controller.limits = limits
        return motors

    def motors_held(self) -> bool:
        return self.t_s - self.armed_at_s < ARMING_DELAY_S

    def _motor_outputs(self, rotor_speeds_rad_s: tuple[float, ...]) -> tuple[float, ...]:
        if self.motors_held():
            return (0.0, 0.0, 0.0, 0.0)  # motors held off after arming
        return super()._motor_outputs(rotor_speeds_rad_s)

    def _start_flying(self) -> None:
        super()._start_flying()
        self.rate_controller.reset(self.measurement.attitude_q)

    def _supervise_setpoints(self, t: float) -> None:
        if not self._booted and t >= self.startup.boot_s:
            # init_ardupilot ends by setting the initial mode: a mode set while booting
            # does not survive it.
            self._booted = True
            if self.mode is not self.initial_mode:
                self.mode = self.initial_mode
            self._note(mavlink.MAV_SEVERITY_INFO, "ArduPilot Ready")
        if self.origin_valid and not self._origin_announced:
            self._origin_announced = True
            self._note(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        if self.position_valid and not self._position_announced:
            self._position_announced = True
            self._note(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")

    def angle_boost(self, meas: Measurement) -> float:
        """``get_throttle_boosted``'s factor: ``clamp(10 c, 0, 1) / clamp(c, 0.1, 1)`` with
        ``c = cos(roll) cos(pitch)`` measured; 1 when ATC_ANGLE_BOOST is off."""
        if not self.params["ATC_ANGLE_BOOST"]:
            return 1.0
        c = q_body_z(meas.attitude_q)[2]
        return min(1.0, max(0.0, 10.0 * c)) / min(1.0, max(0.1, c))

    def _builtin_hover_and_tilt(self) -> tuple[float, float]:
        return self.params["MOT_THST_HOVER"], math.radians(self.params["ANGLE_MAX"] / 100.0)

    def _fly_attitude(self, sp: AttitudeSetpoint, meas: Measurement) -> Vec3:
        # The position law's attitude and thrust go to AC_AttitudeControl as a target
        # (input_quaternion, its yaw rate as feed-forward); its thrust already carries
        # 1 / cos(tilt), so no angle boost on top.
        self._att_cmd = sp.attitude_q
        self._rate_cmd = q_rotate_inv(meas.attitude_q, (0.0, 0.0, sp.yawspeed_rad_s))
        self._thrust_u = sp.thrust
        return self._rate_cmd

    def _curve_param(self) -> float:
        # Thrust_Linearization::thrust_to_actuator, after the mixer
        return self.params["MOT_THST_EXPO"]

    def _takeoff_denial(self) -> CommandResult | None:
        if self.mode is not Mode.OFFBOARD:
            return self._refuse(RESULT_DENIED, "Takeoff denied: mode is not GUIDED")
        return None

    def _accept_position_target(self) -> bool:
        return self.mode is Mode.OFFBOARD  # GUIDED only

    def _mode_after_disarm(self) -> Mode:
        return Mode.OFFBOARD if self.mode is Mode.TAKEOFF else self.mode  # part of GUIDED

    def _mode_after_takeoff(self) -> Mode:
        return Mode.OFFBOARD  # ArduPilot stays in GUIDED
