"""PX4's rules: parameters, custom_mode union, offboard entry and setpoint-loss failsafe,
SET_ATTITUDE_TARGET as ``mavlink_receiver.cpp`` applies it.

Followed from PX4's code (read only; PX4 SITL cannot be built here), as cited in
``../shared/PROTOCOL_NOTES.md``: custom_mode union ``src/modules/commander/px4_custom_mode.h``;
offboard availability ``HealthAndArmingChecks/checks/offboardCheck.cpp`` (a setpoint
newer than COM_OF_LOSS_T, no minimum history); COM_OF_LOSS_T / COM_OBL_RC_ACT
``src/modules/commander/commander_params.c``; SET_ATTITUDE_TARGET
``src/modules/mavlink/mavlink_receiver.cpp``; takeoff/land speeds
``mc_pos_control_params.c`` / ``land_detector``; the body-rate loop
``src/lib/rate_control/rate_control.cpp`` and ``MulticopterRateControl.cpp`` (yaw torque
low-pass), its gains ``mc_rate_control_params.yaml``; the mixer
``src/modules/control_allocator/ControlAllocation/ControlAllocationSequentialDesaturation.cpp``
(MC_AIRMODE 0) on ``ControlAllocationPseudoInverse.cpp``'s normalized matrix, its
saturation fed back as ``ControlAllocator.cpp`` publishes ``control_allocator_status``.

What PX4 tells a companion, from its code and measured on PX4 SITL (``../shared/px4-sitl/``,
two boots, Dec 2026; :class:`Px4Startup`): HEARTBEAT ``system_status``
(``streams/HEARTBEAT.hpp``) UNINIT unless commander's ``pre_flight_checks_pass`` (it can
arm in the current mode: STANDBY), ACTIVE armed, CRITICAL armed with a failsafe; its
``base_mode`` flags from the mode's control flags; ESTIMATOR_STATUS flags as EKF2's
``get_ekf_soln_status``; SYS_STATUS bits as ``streams/SYS_STATUS.hpp`` fills them from
the health report (PREARM_CHECK only ever in health: can arm in the current mode); mode
changes as commander's ``UserModeIntention::change`` (always allowed disarmed; the mode
after a disarm is the last one asked for that allows arming); the telemetry schedule of
PX4's mavlink module on SITL's 4 ms lockstep tick (``mavlink_link``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.control.rotation import q_normalize
from offboard.mavlink.dialect import PX4_MODES, Flavor, Mode, px4_custom_mode
from offboard.types import Quat, Vec3
from sitl_plant.autopilot.base import (
    ATTITUDE_IGNORE,
    NAN4,
    OUTER_EVERY,
    PLANT_DT_S,
    RESULT_ACCEPTED,
    RESULT_TEMPORARILY_REJECTED,
    RESULT_UNSUPPORTED,
    ROLL_PITCH_RATE_IGNORE,
    THRUST_IGNORE,
    YAW_RATE_IGNORE,
    AttitudeTargetEcho,
    Autopilot,
    CommandResult,
    ParamSpec,
)
from sitl_plant.autopilot.px4_control import (
    ATTITUDE_DEFAULTS,
    FLT_EPSILON,
    AttitudeSetpoint,
    PositionGains,
    attitude_control,
)
from sitl_plant.physics import Measurement, VehicleParams

_MODES: dict[Mode, int] = {m: px4_custom_mode(*ms) for m, ms in PX4_MODES.items()}
_BY_NUMBER = {v: k for k, v in _MODES.items()}
_MAIN_ONLY = {1: Mode.MANUAL, 2: Mode.ALTCTL, 3: Mode.POSCTL, 6: Mode.OFFBOARD}  # px4_custom_mode.h

# COM_OBL_RC_ACT: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold,
# 6 terminate, 7 disarm (commander_params.c). None = disarm.
_LOSS_ACTION: dict[int, Mode | None] = {
    0: Mode.POSCTL, 1: Mode.ALTCTL, 2: Mode.MANUAL, 3: Mode.RTL, 4: Mode.LAND,
    5: Mode.HOLD, 6: None, 7: None,
}


# PX4's gz x500 (Tools/simulation/gz/models/x500/model.sdf, read only): Ixx 0.0217,
# Izz 0.04 kg m^2, rotors at (+-0.174, +-0.174) m, 8.55 N each at maxRotVelocity, moment
# constant 0.016 m: the airframe PX4's default rate gains fly. Torque per unit of PX4's
# normalized torque setpoint over inertia (RateController.torque_scale / I):
X500_ROLL_AUTHORITY_RAD_S2 = 4.0 * 0.174 * 8.55 / math.sqrt(2.0) / 0.0217
X500_YAW_AUTHORITY_RAD_S2 = 4.0 * 0.016 * 8.55 / 0.04
RATE_PID_DEFAULTS = {  # mc_rate_control_params.yaml: (P, I, D, FF, K, INT_LIM)
    "ROLL": (0.15, 0.2, 0.003, 0.0, 1.0, 0.3),
    "PITCH": (0.15, 0.2, 0.003, 0.0, 1.0, 0.3),
    "YAW": (0.2, 0.1, 0.0, 0.0, 1.0, 0.3),
}
_INT_LIM = {"ROLL": "MC_RR_INT_LIM", "PITCH": "MC_PR_INT_LIM", "YAW": "MC_YR_INT_LIM"}
_GAIN_KEYS = tuple((f"MC_{a}RATE_K", f"MC_{a}RATE_P", f"MC_{a}RATE_I", f"MC_{a}RATE_D",
                    f"MC_{a}RATE_FF", _INT_LIM[a]) for a in ("ROLL", "PITCH", "YAW"))
_I_FACTOR_RATE_RAD_S = math.radians(400.0)  # rate error at which the I gain reaches 0
IMU_GYRO_CUTOFF_HZ = 40.0  # PX4 defaults: gyro low-pass, and of its derivative (D term)
IMU_DGYRO_CUTOFF_HZ = 20.0  # imu_gyro_parameters.c:172 (PX4 SITL reads 20; it was 30)
MC_YAW_TQ_CUTOFF_HZ = 2.0


class LowPass2p:
    """PX4's ``math::LowPassFilter2p``: a second-order Butterworth low-pass by the
    bilinear transform (pre-warped), at a fixed sample rate."""

    def __init__(self, sample_hz: float, cutoff_hz: float) -> None:
        fr = sample_hz / cutoff_hz
        ohm = math.tan(math.pi / fr)
        c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
        self.b0 = ohm * ohm / c
        self.b1 = 2.0 * self.b0
        self.a1 = 2.0 * (ohm * ohm - 1.0) / c
        self.a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
        self.reset(0.0)

    def reset(self, value: float) -> None:
        # delay elements for a steady input ``value`` (PX4's reset)
        self._d1 = self._d2 = value / (self.b0 + self.b1 + self.b0)

    def update(self, x: float) -> float:
        d0 = x - self._d1 * self.a1 - self._d2 * self.a2
        y = d0 * self.b0 + self._d1 * self.b1 + self._d2 * self.b0
        self._d2, self._d1 = self._d1, d0
        return y


# ControlAllocationPseudoInverse's mix for a quad X in PX4's motor order (1 front right
# CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW) after
# normalizeControlAllocationMatrix: roll and pitch columns scaled to 1/sqrt(2) per motor
# (sqrt(sum of squares / (motors / 2))), yaw to a largest entry of 1, thrust to 1 per motor
# (MC thrust is along -z: a collective setpoint c is thrust_z = -c).
_R2 = math.sqrt(0.5)
MIX_ROLL = (-_R2, _R2, _R2, -_R2)
MIX_PITCH = (_R2, -_R2, _R2, -_R2)
MIX_YAW = (1.0, 1.0, -1.0, -1.0)
MIX_THRUST_Z = (-1.0, -1.0, -1.0, -1.0)
MINIMUM_YAW_MARGIN = 0.15  # mixYaw: the upper bound raised by 15 % of the range for yaw
_TORQUE_ACHIEVED_SQ = 1e-6  # ControlAllocator: torque_setpoint_achieved below this


def _desaturation_gain(vec: tuple[float, ...], u: list[float], lo: float, hi: float) -> float:
    """``computeDesaturationGain``: the sum of the most negative and the most positive
    step along ``vec`` that brings a saturated motor back to its bound."""
    k_min = k_max = 0.0
    for v, x in zip(vec, u, strict=True):
        if abs(v) < FLT_EPSILON:
            continue
        if x < lo:
            k = (lo - x) / v
            k_min, k_max = min(k_min, k), max(k_max, k)
        if x > hi:
            k = (hi - x) / v
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(u: list[float], vec: tuple[float, ...], lo: float, hi: float,
                increase_only: bool = False) -> None:
    """``desaturateActuators``: the full step, then half of what is left (the second step
    without the ``increase_only`` check, as PX4 has it)."""
    gain = _desaturation_gain(vec, u, lo, hi)
    if increase_only and gain < 0.0:
        return
    for i, v in enumerate(vec):
        u[i] += gain * v
    gain = 0.5 * _desaturation_gain(vec, u, lo, hi)
    for i, v in enumerate(vec):
        u[i] += gain * v


def sequential_desaturation(torque: Vec3, thrust: float) -> tuple[list[float], Vec3]:
    """PX4's ``ControlAllocationSequentialDesaturation::allocate`` with MC_AIRMODE 0
    (``mixAirmodeDisabled``, then ``mixYaw``) for the normalized torque setpoint and
    collective thrust (0..1): mix roll, pitch and thrust; only ever *reduce* thrust to
    unsaturate; then give up roll, then pitch; add yaw and desaturate it alone against a
    bound 15 % above full; reduce thrust again if still needed; clip to 0..1.

    Returns each motor's setpoint (0..1, linear thrust: THR_MDL_FAC is applied after, by
    the output driver) and the unallocated torque (setpoint - what the clipped motors
    give, normalized), whose signs are ``control_allocator_status``'s saturation flags."""
    roll, pitch, yaw = torque
    tz = -thrust
    u = [MIX_ROLL[i] * roll + MIX_PITCH[i] * pitch + MIX_THRUST_Z[i] * tz for i in range(4)]
    if min(u) >= 0.0 and max(u) <= 1.0:
        full = [x + m * yaw for x, m in zip(u, MIX_YAW, strict=True)]
        if min(full) >= 0.0 and max(full) <= 1.0:
            return full, (0.0, 0.0, 0.0)  # nothing saturates: every gain below is 0
    _desaturate(u, MIX_THRUST_Z, 0.0, 1.0, increase_only=True)
    _desaturate(u, MIX_ROLL, 0.0, 1.0)
    _desaturate(u, MIX_PITCH, 0.0, 1.0)
    for i in range(4):  # mixYaw
        u[i] += MIX_YAW[i] * yaw
    _desaturate(u, MIX_YAW, 0.0, 1.0 + MINIMUM_YAW_MARGIN)
    _desaturate(u, MIX_THRUST_Z, 0.0, 1.0, increase_only=True)
    u = [min(1.0, max(0.0, x)) for x in u]  # clipActuatorSetpoint
    # _control_allocated = effectiveness * actuators: the columns are orthogonal, so each
    # axis is its column's projection (|roll|^2 = |pitch|^2 = 2, |yaw|^2 = 4)
    achieved = (sum(m * x for m, x in zip(MIX_ROLL, u, strict=True)) / 2.0,
                sum(m * x for m, x in zip(MIX_PITCH, u, strict=True)) / 2.0,
                sum(m * x for m, x in zip(MIX_YAW, u, strict=True)) / 4.0)
    return u, (roll - achieved[0], pitch - achieved[1], yaw - achieved[2])


def unit_torque_n_m(vehicle: VehicleParams) -> Vec3:
    """What one unit of PX4's normalized torque setpoint becomes while no motor saturates
    [N m]: the mix moves each of the 4 motors by 1/sqrt(2) of its thrust in roll or
    pitch (lever ``arm_moment_m``), by all of it in yaw (``torque_ratio_m``)."""
    t_motor = vehicle.max_thrust_n / 4.0
    roll = 4.0 * vehicle.arm_moment_m * t_motor * _R2
    return (roll, roll, 4.0 * vehicle.torque_ratio_m * t_motor)


class RateController:
    """PX4's multicopter body-rate path at the plant's 1 kHz: ``vehicle_angular_velocity``
    (gyro low-passed at IMU_GYRO_CUTOFF, its derivative at IMU_DGYRO_CUTOFF),
    ``RateControl::update`` (``src/lib/rate_control/rate_control.cpp``)::

        torque = K P e + integral - K D d(rate)/dt + FF rate_sp,   e = rate_sp - rate

    the integral ``K I e`` scaled by ``1 - (e / 400 deg/s)^2``, held against the
    allocator's saturation in the direction that deepens it, within
    ``MC_*_INT_LIM``; ``MulticopterRateControl`` low-passes the yaw torque at
    MC_YAW_TQ_CUTOFF. The torque setpoint is normalized: PX4's mixer
    (:func:`sequential_desaturation`: one unit moves each motor of a quad X by 1/sqrt(2)
    of its range in roll or pitch, by all of it in yaw) turns it into ``torque_scale``
    N m while no motor saturates. Default gains: PX4's, carried over at
    equal loop gain from PX4's x500 (``scaled_defaults``), as a user's tuning would."""

    def __init__(self, vehicle: VehicleParams) -> None:
        self.torque_scale = unit_torque_n_m(vehicle)
        hz = 1.0 / PLANT_DT_S
        self._gyro_f = [LowPass2p(hz, IMU_GYRO_CUTOFF_HZ) for _ in range(3)]
        self._dgyro_f = [LowPass2p(hz, IMU_DGYRO_CUTOFF_HZ) for _ in range(3)]
        self._yaw_f = LowPass2p(hz, MC_YAW_TQ_CUTOFF_HZ)
        self.reset()

    @staticmethod
    def scaled_defaults(vehicle: VehicleParams) -> dict[str, float]:
        """PX4's MC_*RATE_P/I/D for this vehicle: its defaults times the x500's control
        authority over this vehicle's (torque per unit setpoint over inertia)."""
        ixx, iyy, izz = vehicle.inertia_kg_m2
        roll, _, yaw = unit_torque_n_m(vehicle)
        scale = {"ROLL": X500_ROLL_AUTHORITY_RAD_S2 / (roll / ixx),
                 "PITCH": X500_ROLL_AUTHORITY_RAD_S2 / (roll / iyy),
                 "YAW": X500_YAW_AUTHORITY_RAD_S2 / (yaw / izz)}
        out = {}
        for axis, (p, i, d, _ff, _k, _lim) in RATE_PID_DEFAULTS.items():
            k = scale[axis]
            out.update({f"MC_{axis}RATE_P": round(p * k, 4), f"MC_{axis}RATE_I": round(i * k, 4),
                        f"MC_{axis}RATE_D": round(d * k, 5)})
        return out

    def reset(self) -> None:
        self._int = [0.0, 0.0, 0.0]
        self._w_prev: list[float] | None = None
        self.saturation = ((False, False, False), (False, False, False))  # (pos, neg)
        self._yaw_f.reset(0.0)

    def update(self, cmd: Vec3, gyro: Vec3, params: dict[str, float], dt: float,
               landed: bool = False) -> Vec3:
        """PX4's normalized torque setpoint (the mixer's input; ``torque_scale`` N m per
        unit when no motor saturates) for the body-rate setpoint ``cmd`` [rad/s]."""
        w = [self._gyro_f[i].update(gyro[i]) for i in range(3)]
        if self._w_prev is None:
            self._w_prev = w
            for i in range(3):
                self._dgyro_f[i].reset(0.0)
        dw = [self._dgyro_f[i].update((w[i] - self._w_prev[i]) / dt) for i in range(3)]
        self._w_prev = w
        sat_pos, sat_neg = self.saturation
        torque = []
        for i, (k_key, p_key, i_key, d_key, ff_key, lim_key) in enumerate(_GAIN_KEYS):
            k = params[k_key]
            e = cmd[i] - w[i]
            torque.append(k * (params[p_key] * e - params[d_key] * dw[i]) + self._int[i]
                          + params[ff_key] * cmd[i])
            if not landed:
                if sat_pos[i]:
                    e = min(e, 0.0)
                if sat_neg[i]:
                    e = max(e, 0.0)
                i_factor = max(0.0, 1.0 - (e / _I_FACTOR_RATE_RAD_S) ** 2)
                lim = params[lim_key]
                self._int[i] = max(-lim, min(lim, self._int[i]
                                             + i_factor * k * params[i_key] * e * dt))
        torque[2] = self._yaw_f.update(torque[2])
        return (torque[0], torque[1], torque[2])


@dataclass(frozen=True, slots=True)
class RateSetpoint:
    """PX4 OFFBOARD SET_ATTITUDE_TARGET: body rates, or with ``attitude_q`` an attitude
    target (``body_rates_rad_s`` then holds the yaw-rate feed-forward only)."""

    body_rates_rad_s: Vec3
    thrust_normalized: float
    t_s: float
    attitude_q: Quat | None = None  # body FRD -> NED, unit
    type_mask: int = ATTITUDE_IGNORE



def rate_pid_specs(vehicle: VehicleParams) -> dict[str, ParamSpec]:
    """mc_rate_control's parameters (ranges from mc_rate_control_params.yaml), the gains'
    defaults scaled to the vehicle (``RateController.scaled_defaults``)."""
    gains = RateController.scaled_defaults(vehicle)
    specs = {}
    for axis, (_p, _i, _d, ff, k, lim) in RATE_PID_DEFAULTS.items():
        specs.update({
            f"MC_{axis}RATE_P": ParamSpec(gains[f"MC_{axis}RATE_P"], 0.0, 0.6, False,
                                          f"{axis.lower()} rate P"),
            f"MC_{axis}RATE_I": ParamSpec(gains[f"MC_{axis}RATE_I"], 0.0, 1.0, False,
                                          f"{axis.lower()} rate I"),
            f"MC_{axis}RATE_D": ParamSpec(gains[f"MC_{axis}RATE_D"], 0.0, 0.01, False,
                                          f"{axis.lower()} rate D"),
            f"MC_{axis}RATE_FF": ParamSpec(ff, 0.0, 1.0, False, f"{axis.lower()} rate FF"),
            f"MC_{axis}RATE_K": ParamSpec(k, 0.01, 5.0, False, f"{axis.lower()} rate K"),
            _INT_LIM[axis]: ParamSpec(lim, 0.0, 1.0, False,
                                      f"{axis.lower()} rate integrator limit"),
        })
    return specs


@dataclass(frozen=True, slots=True)
class Px4Startup:
    """PX4 SITL's boot, in seconds of PX4's clock from power-on (its stamps). Measured on
    ``../shared/px4-sitl/`` (two boots, Dec 2026; ESTIMATOR_STATUS asked at 10 Hz on the
    second): GPS_RAW_INT 3-D fix (10 satellites) from its first message at 0.14 s;
    HIGHRES_IMU, LOCAL_POSITION_NED and ODOMETRY from 0.25-0.28 s (EKF2 publishes its
    local position, zeros at first, long before it is valid); ESTIMATOR_STATUS and
    SYS_STATUS from 0.34 s, flags 0x480 (CONST_POS_MODE, GPS_GLITCH); GPS_GLOBAL_ORIGIN
    stamped 0.64 s; flags 0xa4 (vertical velocity and position) at 0.84 s; the first
    HEARTBEAT at 1.16 / 1.24 s, UNINIT; ATTITUDE and ATTITUDE_QUATERNION from 1.60 s
    (EKF2's attitude aligned), flags 0xe5 (attitude, AGL) at 1.64 s; HOME_POSITION stamped
    2.16 / 2.24 s; GLOBAL_POSITION_INT from 2.70 s and flags 0x3ff (horizontal position,
    GPS aiding) at 2.84 s; HEARTBEAT STANDBY (pre-flight checks pass) at 4.17 / 4.27 s.
    PX4's clock starts about 0.3 s after the process. :meth:`scaled` keeps the shape for a
    shorter boot (tests)."""

    telemetry_s: float = 0.25
    estimator_s: float = 0.34
    origin_s: float = 0.64
    vertical_s: float = 0.84
    heartbeat_s: float = 1.2
    attitude_s: float = 1.6
    home_s: float = 2.2
    position_s: float = 2.8
    checks_s: float = 4.2

    @classmethod
    def scaled(cls, position_s: float) -> Px4Startup:
        """The measured boot compressed (or stretched) so that EKF2 has its position at
        ``position_s``, every other event in proportion."""
        k = position_s / cls().position_s
        return cls(**{f.name: k * getattr(cls(), f.name) for f in dataclasses.fields(cls)})


FAST_PX4_STARTUP = Px4Startup.scaled(Px4Startup().position_s * 0.5 / Px4Startup().checks_s)
"""The default: the measured shape with the pre-flight checks passing at 0.5 s (position
at 0.33 s), as fast as the plant's PX4 flavour always armed; ``sitl-plant --ekf-delay-s
2.8`` runs the measured boot."""

# ESTIMATOR_STATUS_FLAGS (common.xml), as EKF2's get_ekf_soln_status (ekf_helper.cpp) sets
# them on PX4 SITL (measured): 0x480 (CONST_POS_MODE 128 | GPS_GLITCH 1024) first, 0xa4
# (+ VELOCITY_VERT 4, POS_VERT_ABS 32, glitch gone), 0xe5 (+ ATTITUDE 1, POS_VERT_AGL 64),
# 0x3ff at rest with GPS (+ VELOCITY_HORIZ 2, POS_HORIZ_REL 8, POS_HORIZ_ABS 16,
# PRED_POS_HORIZ_REL 256, PRED_POS_HORIZ_ABS 512), 0x37f away from rest (CONST_POS_MODE is
# EKF2's vehicle_at_rest too: ``fake_pos || valid_fake_pos || vehicle_at_rest``).
EST_FLAGS_BOOT = 0x480
EST_FLAGS_VERTICAL = 0xA4
EST_FLAGS_ATTITUDE = 0xE5
EST_FLAGS_POSITION = 0x3FF
AT_REST_AFTER_DISARM_S = 2.2
"""EKF2's vehicle_at_rest comes back this long after a disarm on the ground: the land
detector's at_rest is "landed and no IMU vibration for 1 s" (LandDetector.cpp
UpdateVehicleAtRest), and SIH's IMU noise drops only once its motors' thrust has decayed
(T_TAU). Measured 2.2 s after the disarm (ESTIMATOR_STATUS at 10 Hz); cleared at arming."""

# SYS_STATUS (streams/SYS_STATUS.hpp from commander's health_report), as measured on PX4
# SITL: (present, enabled, health). Before the sensors are up nothing is present yet the
# health bits read healthy; then gyro, accel, mag, baro, XY position, logging, battery
# present (RC_RECEIVER enabled, never healthy: SITL has no RC); GPS present with the
# position. MAV_SYS_STATUS_PREARM_CHECK is never present or enabled, only healthy while
# PX4 can arm in its current mode.
SYS_SENSORS_BOOT = (0x0, 0x0, 0x321C83F)
SYS_SENSORS_ATTITUDE = (0x300400F, 0x301400F, 0x320883F)
SYS_SENSORS_POSITION = (0x300402F, 0x301402F, 0x320C83F)
SYS_LOGGING = mavlink.MAV_SYS_STATUS_LOGGING
"""The logger stops at the first disarm after an arm (``logger`` "closed logfile"): the
LOGGING bit leaves present and enabled then (measured)."""

_NO_ARMING = frozenset({Mode.LAND, Mode.RTL})
"""Modes that prevent arming (``ModeUtil/mode_requirements.cpp``
mode_req_prevent_arming: AUTO_RTL, AUTO_LAND among the ones modelled)."""
_AUTO_MODES = frozenset({Mode.TAKEOFF, Mode.HOLD, Mode.MISSION, Mode.RTL, Mode.LAND})
_MANUAL_MODES = frozenset({Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL})


class Px4Autopilot(Autopilot):
    """PX4 multicopter (PX4 main of July 2025, as PX4 SITL runs it: commander, mavlink
    receiver and streams, mc_rate_control, control_allocator)."""

    flavor = Flavor.PX4
    initial_mode = Mode.HOLD  # measured: PX4 SITL boots in AUTO.LOITER (no RC)
    no_position_text = "Arming denied: Resolve system health failures first"
    # PX4 SITL runs in lockstep at 250 Hz (SIH's loop, IMU_INTEG_RATE 250): every topic
    # and stamp is on a 4 ms grid; EKF2 publishes its local position (so ODOMETRY and the
    # global position) and estimator status every other IMU sample (stamps 8 ms apart).
    telemetry_tick_s = 0.004
    telemetry_stream_rule = "px4"
    telemetry_topics: ClassVar[dict[str, tuple[float, float]]] = {
        "LOCAL_POSITION_NED": (0.008, 0.004), "ODOMETRY": (0.008, 0.004),
        "GLOBAL_POSITION_INT": (0.008, 0.004), "ESTIMATOR_STATUS": (0.008, 0.004),
        "GPS_RAW_INT": (0.124, 0.02)}  # the GPS: 124 / 128 ms apart, 8 Hz (one period)
    # mavlink_main.cpp: HEARTBEAT and STATUSTEXT, then the onboard mode's streams in the
    # order configured (a tick's messages go out in this order: measured HIGHRES_IMU,
    # LOCAL_POSITION_NED, ATTITUDE, ODOMETRY, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT)
    telemetry_send_order = (
        "HEARTBEAT", "TIMESYNC", "HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY",
        "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "BATTERY_STATUS", "ESTIMATOR_STATUS",
        "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "GPS_GLOBAL_ORIGIN", "GPS_RAW_INT",
        "HOME_POSITION", "POSITION_TARGET_LOCAL_NED", "SYS_STATUS", "SYSTEM_TIME", "VFR_HUD")
    announces_origin = False  # PX4 streams GPS_GLOBAL_ORIGIN (1 Hz) and HOME_POSITION

    def __init__(self, vehicle: VehicleParams, *args,
                 startup: Px4Startup = FAST_PX4_STARTUP, **kwargs) -> None:
        self.startup = startup
        self.rate_controller = RateController(vehicle)
        hz = 1.0 / PLANT_DT_S  # vehicle_angular_velocity for telemetry, as the rate loop's
        self._rates_f = [LowPass2p(hz, IMU_GYRO_CUTOFF_HZ) for _ in range(3)]
        self._rates: Vec3 = (0.0, 0.0, 0.0)
        self.failsafe = False  # vehicle_status.failsafe: a failsafe action is running
        self._disarmed_at_s = -math.inf
        self._was_armed = False
        self._mode_after_disarming = self.initial_mode
        super().__init__(vehicle, *args, **kwargs)

    def step(self) -> None:
        super().step()
        g = self.reported.gyro_rad_s
        f = self._rates_f
        self._rates = (f[0].update(g[0]), f[1].update(g[1]), f[2].update(g[2]))

    # -- what PX4 reports -------------------------------------------------------------------

    @property
    def position_valid(self) -> bool:
        return self.t_s >= self.startup.position_s

    @property
    def origin_valid(self) -> bool:
        return self.t_s >= self.startup.origin_s

    @property
    def pre_flight_checks_pass(self) -> bool:
        """commander's ``pre_flight_checks_pass``: PX4 could arm in the current mode
        (``HealthAndArmingChecks::canArm``): booted and its estimate valid, a mode that
        allows arming, and in OFFBOARD an offboard signal (``offboardCheck.cpp``)."""
        return (self.t_s >= self.startup.checks_s and self.mode not in _NO_ARMING
                and (self.mode is not Mode.OFFBOARD or self.offboard_stream_ok))

    @property
    def system_status(self) -> int:
        """``streams/HEARTBEAT.hpp``: ACTIVE armed (CRITICAL with a failsafe), STANDBY only
        while the pre-flight checks pass, otherwise UNINIT: no BOOT state."""
        if self.armed:
            return mavlink.MAV_STATE_CRITICAL if self.failsafe else mavlink.MAV_STATE_ACTIVE
        return (mavlink.MAV_STATE_STANDBY if self.pre_flight_checks_pass
                else mavlink.MAV_STATE_UNINIT)

    @property
    def base_mode(self) -> int:
        """``HEARTBEAT.hpp``: the mode's vehicle_control_mode flags as MAV_MODE_FLAGs
        (measured: AUTO modes 29, POSCTL 81, OFFBOARD 17 with a position or attitude
        setpoint, 1 without or with rates; + 128 armed)."""
        flags = super().base_mode
        stabilize = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in _AUTO_MODES:
            flags |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                      | stabilize)
        elif self.mode in _MANUAL_MODES:
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | stabilize
        elif self._position_sp is not None or (
                self._attitude_sp is not None and self._attitude_sp.attitude_q is not None):
            flags |= stabilize  # OFFBOARD flying position or attitude
        return flags

    @property
    def vehicle_at_rest(self) -> bool:
        """EKF2's ``vehicle_at_rest`` as measured: disarmed on the ground, from boot or
        ``AT_REST_AFTER_DISARM_S`` after a disarm."""
        return (not self.armed and not self.airborne
                and self.t_s - self._disarmed_at_s >= AT_REST_AFTER_DISARM_S)

    @property
    def estimator_flags(self) -> int:
        st, t = self.startup, self.t_s
        if t < st.vertical_s:
            return EST_FLAGS_BOOT
        if t < st.attitude_s:
            return EST_FLAGS_VERTICAL
        if t < st.position_s:
            return EST_FLAGS_ATTITUDE
        return EST_FLAGS_POSITION if self.vehicle_at_rest else \
            EST_FLAGS_POSITION & ~mavlink.ESTIMATOR_CONST_POS_MODE

    @property
    def sys_status_sensors(self) -> tuple[int, int, int]:
        st, t = self.startup, self.t_s
        if t < st.attitude_s:
            return SYS_SENSORS_BOOT
        if t < st.position_s:
            present, enabled, health = SYS_SENSORS_ATTITUDE
        else:
            present, enabled, health = SYS_SENSORS_POSITION
        if self._was_armed and not self.armed:
            present, enabled = present & ~SYS_LOGGING, enabled & ~SYS_LOGGING
        if self.pre_flight_checks_pass:
            health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK  # health_report.can_arm_mode_flags
        return present, enabled, health

    def telemetry_available(self, name: str) -> bool:
        """What PX4 has published at this point of its boot (:class:`Px4Startup`); EKF2's
        local position and odometry are sent from its start, valid or not."""
        st, t = self.startup, self.t_s
        first = {"HEARTBEAT": st.heartbeat_s, "ATTITUDE": st.attitude_s,
                 "ATTITUDE_QUATERNION": st.attitude_s, "ESTIMATOR_STATUS": st.estimator_s,
                 "SYS_STATUS": st.estimator_s, "GLOBAL_POSITION_INT": st.position_s,
                 "HOME_POSITION": st.home_s, "GPS_GLOBAL_ORIGIN": st.origin_s}
        return t >= first.get(name, st.telemetry_s)

    @property
    def reported_rates_rad_s(self) -> Vec3:
        """ATTITUDE(_QUATERNION) rates are PX4's ``vehicle_angular_velocity``: the gyro
        low-passed at IMU_GYRO_CUTOFF (40 Hz), as the rate loop sees it; HIGHRES_IMU
        carries the raw gyro."""
        return self._rates

    # -- commander --------------------------------------------------------------------------

    def command(self, command_id: int, params: tuple[float, ...]) -> CommandResult:
        if command_id == mavlink.MAV_CMD_RUN_PREARM_CHECKS:
            # Commander.cpp: _health_and_arming_checks.update(true), ACCEPTED; PX4 reports
            # the failing checks as events (EVENT, 410), none as STATUSTEXT (measured:
            # three requests during boot, in OFFBOARD without a signal, after a landing)
            return CommandResult(RESULT_ACCEPTED)
        return super().command(command_id, params)

    def set_mode(self, mode: Mode) -> CommandResult:
        """``UserModeIntention::change``: always allowed while disarmed (the mode need not
        be runnable then); armed, PX4's rules (``_mode_denial``). The mode taken after a
        disarm is the last one asked for that allows arming (``_nav_state_after_disarming``,
        AUTO.LOITER at boot). A mode asked for ends a failsafe."""
        result = super().set_mode(mode)
        if result.result == RESULT_ACCEPTED:
            self.failsafe = False
            if mode not in _NO_ARMING:
                self._mode_after_disarming = mode
        return result

    def _mode_after_disarm(self) -> Mode:
        return self._mode_after_disarming

    def _mode_after_takeoff(self) -> Mode:
        self._mode_after_disarming = Mode.HOLD  # navigator: takeoff done -> AUTO.LOITER
        return Mode.HOLD

    def arm(self, force: bool = False) -> CommandResult:
        result = super().arm(force)
        if self.armed:
            self._was_armed = True
        return result

    def _disarm(self, why: str) -> None:
        super()._disarm(why)
        self.failsafe = False
        self._disarmed_at_s = self.t_s

    # -- inner loop: mc_rate_control (RateController) -------------------------------------

    def _rate_control(self, meas: Measurement) -> Vec3:
        return self.rate_controller.update(self._rate_cmd, meas.gyro_rad_s, self.params,
                                           PLANT_DT_S, landed=not self.airborne)

    def _mix(self, thrust: float, control: Vec3) -> tuple[float, ...]:
        motors, unallocated = sequential_desaturation(control, thrust)
        # MulticopterRateControl: with the torque setpoint not achieved, an axis is
        # saturated in the sign of its unallocated torque (the integrator stops there)
        if sum(x * x for x in unallocated) < _TORQUE_ACHIEVED_SQ:
            self.rate_controller.saturation = ((False,) * 3, (False,) * 3)
        else:
            self.rate_controller.saturation = (tuple(x > FLT_EPSILON for x in unallocated),
                                               tuple(x < -FLT_EPSILON for x in unallocated))
        return tuple(motors)

    def _start_flying(self) -> None:
        super()._start_flying()
        self.rate_controller.reset()

    @classmethod
    def param_specs(cls, vehicle: VehicleParams) -> dict[str, ParamSpec]:
        # The hover thrust defaults to the vehicle's true value, as if PX4's hover-thrust
        # estimator had converged.
        hover = round(vehicle.hover_thrust_linear, 4)
        return {
            "MPC_THR_HOVER": ParamSpec(hover, 0.1, 0.8, False, "hover thrust, normalized"),
            "THR_MDL_FAC": ParamSpec(vehicle.thrust_curve_factor, 0.0, 1.0, False,
                                     "thrust curve factor f"),
            "COM_OF_LOSS_T": ParamSpec(1.0, 0.0, 60.0, False, "offboard loss timeout in s"),
            "COM_OBL_RC_ACT": ParamSpec(0, 0, 7, True, "offboard loss action"),
            "MPC_TILTMAX_AIR": ParamSpec(45.0, 20.0, 89.0, False, "max tilt in deg"),
            # multicopter_takeoff_land_params.c, commander_params.c
            "MPC_LAND_SPEED": ParamSpec(0.7, 0.6, 10.0, False, "landing descent rate, m/s"),
            "MPC_LAND_ALT1": ParamSpec(10.0, 0.0, 122.0, False,
                                       "below it the landing slows from MPC_Z_VEL_MAX_DN, m"),
            "MPC_LAND_ALT2": ParamSpec(5.0, 0.0, 122.0, False,
                                       "below it the landing descends at MPC_LAND_SPEED, m"),
            "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, 0.5, 4.0, False, "max descent velocity, m/s"),
            "COM_DISARM_LAND": ParamSpec(2.0, -1.0, 20.0, False,
                                         "auto-disarm after landing in s (<= 0: off)"),
            # mc_att_control_params.c: bound PX4's own attitude controller, not offboard
            # body rates (mavlink_receiver.cpp passes those on unclamped).
            "MC_ROLLRATE_MAX": ParamSpec(220.0, 0.0, 1800.0, False, "max roll rate, deg/s"),
            "MC_PITCHRATE_MAX": ParamSpec(220.0, 0.0, 1800.0, False, "max pitch rate, deg/s"),
            "MC_YAWRATE_MAX": ParamSpec(200.0, 0.0, 1800.0, False, "max yaw rate, deg/s"),
            **rate_pid_specs(vehicle),
            # mc_att_control_params.c: PX4's attitude P law (px4_control.attitude_control)
            "MC_ROLL_P": ParamSpec(ATTITUDE_DEFAULTS["MC_ROLL_P"], 0.0, 12.0, False,
                                   "roll attitude P, 1/s"),
            "MC_PITCH_P": ParamSpec(ATTITUDE_DEFAULTS["MC_PITCH_P"], 0.0, 12.0, False,
                                    "pitch attitude P, 1/s"),
            "MC_YAW_P": ParamSpec(ATTITUDE_DEFAULTS["MC_YAW_P"], 0.0, 5.0, False,
                                  "yaw attitude P, 1/s"),
            "MC_YAW_WEIGHT": ParamSpec(ATTITUDE_DEFAULTS["MC_YAW_WEIGHT"], 0.0, 1.0, False,
                                       "yaw weight of the attitude"),
        }

    @property
    def custom_mode(self) -> int:
        return _MODES[self.mode]

    @property
    def land_disarm_s(self) -> float:
        return self.params["COM_DISARM_LAND"]

    @property
    def land_speed_m_s(self) -> float:
        return self.params["MPC_LAND_SPEED"]

    def descent_speed_m_s(self, height_m: float) -> float:
        """``FlightTaskAuto::_prepareLandSetpoints``: MPC_Z_VEL_MAX_DN down to MPC_LAND_ALT1,
        slowing linearly to MPC_LAND_SPEED at MPC_LAND_ALT2 and below (ALT1 raised to ALT2
        if set under it, as ``updateParams`` does; no range sensor, so no crawl). Measured
        on PX4 SITL from 10 m with 3 / 4 m / 1.5 m / 1.2 m/s: 2.4-3.0 m/s from 9 to 4 m,
        1.7 m/s at 1.3 m."""
        p = self.params
        alt2 = p["MPC_LAND_ALT2"]
        alt1 = max(p["MPC_LAND_ALT1"], alt2)
        slow, fast = p["MPC_LAND_SPEED"], p["MPC_Z_VEL_MAX_DN"]
        if height_m <= alt2:
            return slow
        if height_m >= alt1:
            return fast
        return slow + (fast - slow) * (height_m - alt2) / (alt1 - alt2)

    def _position_gains(self) -> PositionGains:
        return PositionGains(vel_max_down_m_s=self.params["MPC_Z_VEL_MAX_DN"])

    @property
    def offboard_stream_ok(self) -> bool:
        """Offboard is available while a setpoint newer than COM_OF_LOSS_T exists
        (``HealthAndArmingChecks/checks/offboardCheck.cpp``: no minimum stream history,
        whatever the docs' "proof of life" says; MAVSDK's examples start offboard right
        after the first setpoint)."""
        return (self._last_sp_s is not None
                and self.t_s - self._last_sp_s <= self.params["COM_OF_LOSS_T"])

    def set_custom_mode(self, custom_mode: int) -> CommandResult:
        main_mode = (custom_mode >> 16) & 0xFF
        mode = _BY_NUMBER.get(custom_mode & 0xFFFF0000)
        if mode is None:  # non-AUTO main modes ignore the sub mode
            mode = _MAIN_ONLY.get(main_mode)
        if mode is None:
            return self._refuse(RESULT_UNSUPPORTED, f"mode {custom_mode:#x} not supported")
        return self.set_mode(mode)

    def _custom_mode_of_command(self, params: tuple[float, ...]) -> int:
        return px4_custom_mode(int(params[1]), int(params[2]))

    def set_attitude_target(self, type_mask: int, body_rates_rad_s: Vec3,
                            thrust: float, q: Quat | None = None) -> bool:
        """SET_ATTITUDE_TARGET as PX4 applies it; returns False when it is not taken.

        ``q`` is the message's attitude (w, x, y, z), body FRD -> NED (MAVLink: it
        rotates LOCAL_NED to BODY_FRD axes, the same quaternion as ATTITUDE_QUATERNION
        reports); ``None`` (callers that do not pass it) refuses attitude targets.

        PX4 (mavlink_receiver.cpp): with the attitude used (bit 128 clear) it flies ``q``
        (normalized) with scalar thrust 0..1 and takes only the yaw rate as feed-forward
        (``yaw_sp_move_rate``, unless bit 4); otherwise it uses body rates when neither
        the roll- nor the pitch-rate ignore bit (1, 2) is set. It reads the thrust unless
        bit 64 is set, and only a setpoint with thrust counts as an offboard signal
        (PR 27627). The attitude loop is PX4's P law (:func:`attitude_control`, MC_*_P
        4.0/4.0/2.8, MC_YAW_WEIGHT 0.4) into the rate loop.
        """
        use_att = not type_mask & ATTITUDE_IGNORE
        if type_mask & THRUST_IGNORE or (use_att and q is None) or (
                not use_att and type_mask & ROLL_PITCH_RATE_IGNORE):
            return False
        values = (*body_rates_rad_s, thrust, *(q if use_att else ()))
        if not all(math.isfinite(v) for v in values):
            return False
        q_d: Quat | None = None
        if use_att:
            # mavlink_receiver.cpp: `if (attitude) {... yaw_sp_move_rate = (type_mask &
            # ..._BODY_YAW_RATE_IGNORE) ? NAN : body_yaw_rate ...} else if (body_rates)`:
            # the attitude wins over rates, and only the yaw rate is feed-forward.
            if math.sqrt(sum(c * c for c in q)) < 1e-6:
                return False
            q_d = q_normalize(tuple(float(c) for c in q))
            rates = (0.0, 0.0, 0.0 if type_mask & YAW_RATE_IGNORE else float(body_rates_rad_s[2]))
        else:
            rates = body_rates_rad_s
            if type_mask & YAW_RATE_IGNORE:
                rates = (rates[0], rates[1], 0.0)
        t = self.t_s
        self._last_sp_s = t
        u = min(1.0, max(0.0, thrust))
        self._attitude_sp = RateSetpoint(rates, u, t, q_d, type_mask)
        self._position_sp = None
        if use_att:
            echo_rates = (math.nan, math.nan, math.nan if type_mask & YAW_RATE_IGNORE else rates[2])
        else:
            echo_rates = rates
        if self.mode is Mode.OFFBOARD:  # streamed before the switch: not applied yet
            self._att_echo = AttitudeTargetEcho(t, q_d or NAN4, echo_rates, u, type_mask)
            self._pos_echo = None
        return True


    def _attitude_control(self, step: int, meas: Measurement) -> None:
        sp = self._attitude_sp
        if sp.attitude_q is None:
            self._rate_cmd = sp.body_rates_rad_s
        elif step % OUTER_EVERY == 0:
            # PX4 mc_att_control (AttitudeControl::update) at 250 Hz, yaw-rate ff.
            self._rate_cmd = attitude_control(meas.attitude_q, sp.attitude_q,
                                              sp.body_rates_rad_s[2], self.params)
        self._thrust_u = sp.thrust_normalized
        if self._thrust_u > 0.0 and not self.airborne:
            self._start_flying()

    def _builtin_hover_and_tilt(self) -> tuple[float, float]:
        return self.params["MPC_THR_HOVER"], math.radians(self.params["MPC_TILTMAX_AIR"])

    def _fly_attitude(self, sp: AttitudeSetpoint, meas: Measurement) -> Vec3:
        # mc_pos_control -> vehicle_attitude_setpoint -> mc_att_control
        self._rate_cmd = attitude_control(meas.attitude_q, sp.attitude_q, sp.yawspeed_rad_s,
                                          self.params)
        self._att_cmd = None
        self._thrust_u = sp.thrust
        return self._rate_cmd

    def _curve_param(self) -> float:
        return self.params["THR_MDL_FAC"]  # inverted in PX4's output stage (mixer_module)

    def _arm_denial(self) -> CommandResult | None:
        # Commander::arm: canArm(nav_state) false -> "Arming denied: Resolve system health
        # failures first", answered TEMPORARILY_REJECTED (Commander.cpp handle_command)
        if not self.pre_flight_checks_pass:
            return self._refuse(RESULT_TEMPORARILY_REJECTED, self.no_position_text)
        return None

    def _mode_denial(self, mode: Mode) -> CommandResult | None:
        # UserModeIntention::change: disarmed every mode is taken; armed only a runnable one
        if self.armed and mode is Mode.OFFBOARD and not self.offboard_stream_ok:
            return self._refuse(RESULT_TEMPORARILY_REJECTED,
                                "Switching to Offboard denied: no offboard signal")
        return None

    def _accept_position_target(self) -> bool:
        self._last_sp_s = self.t_s  # a position target is an offboard signal too
        return True

    def _supervise_setpoints(self, t: float) -> None:
        # Offboard setpoint loss (COM_OF_LOSS_T -> COM_OBL_RC_ACT); a failsafe acts only
        # armed (disarmed, OFFBOARD without a signal just fails the pre-flight checks)
        if self.armed and self.mode is Mode.OFFBOARD and (
                self._last_sp_s is None or t - self._last_sp_s > self.params["COM_OF_LOSS_T"]):
            action = _LOSS_ACTION[int(self.params["COM_OBL_RC_ACT"])]
            self._note(mavlink.MAV_SEVERITY_WARNING, "Offboard signal lost: failsafe")
            # the user's intention stays OFFBOARD (UserModeIntention): the mode after a
            # disarm, as measured (PX4 SITL came back to OFFBOARD, UNINIT, after the
            # failsafe's landing)
            self._attitude_sp = None
            self._position_sp = None
            if action is None:
                self._disarm("Disarmed: offboard loss")
                self.mode = Mode.POSCTL
            else:
                # Leave offboard to a position hold here, then run the action; PX4 is in
                # failsafe while it runs (HEARTBEAT CRITICAL, measured).
                self._pos_ctrl.reset()
                self.mode = Mode.POSCTL
                self._hold_here()
                Autopilot.set_mode(self, action)
                self.failsafe = True
