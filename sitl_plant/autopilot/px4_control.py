"""PX4's multicopter position and attitude laws, as the plant's autopilots fly them on their
own (take-off, hold, land, RTL, SET_POSITION_TARGET_LOCAL_NED; PX4's attitude targets).

Followed from PX4's code (read only; PX4 SITL cannot be built here):
``src/modules/mc_pos_control/PositionControl/PositionControl.cpp`` (``_positionControl``,
``_velocityControl``, ``_accelerationControl``), ``ControlMath.cpp`` (``limitTilt``,
``constrainXY``, ``bodyzToAttitude``), ``src/modules/mc_att_control/AttitudeControl/
AttitudeControl.cpp`` (``setProportionalGain``, ``update``) and ``matrix::Quaternion(src,
dst)``; defaults from ``mc_pos_control_params.c`` and ``mc_att_control_params.c``.

The plant's ArduPilot flavour uses the position law too (ArduPilot's ``AC_PosControl`` is
not modelled: its take-off, land and RTL are PX4's law feeding ArduPilot's attitude
path). Nothing here comes from the companion: what the vehicle does with a position
target or in LAND is the autopilot's, not our controller's, so a shared mistake cannot
hide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.rotation import (
    cross,
    dot,
    q_body_z,
    q_conj,
    q_from_axes,
    q_mul,
    q_normalize,
    q_rotate_inv,
)
from offboard.types import Quat, Vec3

ONE_G_M_S2 = 9.80665  # CONSTANTS_ONE_G
FLT_EPSILON = 1.1920929e-07  # PX4's comparisons with float epsilon
VELD_LP_HZ = 5.0  # MPC_VELD_LP: the velocity derivative's low-pass (the D term's input)


@dataclass(frozen=True, slots=True)
class PositionGains:
    """``mc_pos_control_params.c`` defaults (the names in each comment)."""

    pos_p: Vec3 = (0.95, 0.95, 1.0)  # MPC_XY_P, MPC_Z_P [1/s]
    vel_p: Vec3 = (1.8, 1.8, 4.0)  # MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC [1/s]
    vel_i: Vec3 = (0.4, 0.4, 2.0)  # MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC [1/s^2]
    vel_d: Vec3 = (0.2, 0.2, 0.0)  # MPC_XY_VEL_D_ACC, MPC_Z_VEL_D_ACC [-]
    vel_max_xy_m_s: float = 12.0  # MPC_XY_VEL_MAX
    vel_max_up_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    vel_max_down_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    thr_min: float = 0.12  # MPC_THR_MIN
    thr_max: float = 1.0  # MPC_THR_MAX
    thr_xy_margin: float = 0.3  # MPC_THR_XY_MARG


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """``vehicle_attitude_setpoint``: attitude (body FRD -> NED), collective thrust
    (0..1, linear), the yaw-rate feed-forward [rad/s], and the acceleration asked
    [m/s^2, NED] (for the echoed target)."""

    attitude_q: Quat
    thrust: float
    yawspeed_rad_s: float
    accel_m_s2: Vec3


class PositionControl:
    """``PositionControl::update`` at 250 Hz: position P -> velocity PID -> acceleration ->
    a thrust vector in PX4's normalized units (hover thrust for 1 g, tilt limited, vertical
    first within MPC_THR_MAX keeping MPC_THR_XY_MARG for the horizontal, anti-windup as
    PX4's), then ``bodyzToAttitude`` with the yaw setpoint."""

    def __init__(self, hover_thrust: float, tilt_max_rad: float,
                 gains: PositionGains | None = None) -> None:
        self.hover = hover_thrust
        self.tilt_max = tilt_max_rad
        self.g = gains or PositionGains()
        self.reset()

    def reset(self) -> None:
        self._vel_int = [0.0, 0.0, 0.0]
        self._v_prev: Vec3 | None = None
        self._vel_dot = [0.0, 0.0, 0.0]

    def update(self, pos: Vec3, vel: Vec3, pos_sp: Vec3, vel_ff: Vec3, acc_ff: Vec3,
               yaw_sp_rad: float, yawspeed_rad_s: float, dt: float) -> AttitudeSetpoint:
        g = self.g
        # the velocity derivative, low-passed at MPC_VELD_LP (the D term's input)
        if self._v_prev is not None:
            a = dt / (dt + 1.0 / (2.0 * math.pi * VELD_LP_HZ))
            for i in range(3):
                self._vel_dot[i] += a * ((vel[i] - self._v_prev[i]) / dt - self._vel_dot[i])
        self._v_prev = vel
        # _positionControl
        vp = [(pos_sp[i] - pos[i]) * g.pos_p[i] for i in range(3)]
        vsp = [vp[i] + vel_ff[i] for i in range(3)]
        vsp[0], vsp[1] = constrain_xy((vp[0], vp[1]), (vsp[0] - vp[0], vsp[1] - vp[1]),
                                      g.vel_max_xy_m_s)
        vsp[2] = min(g.vel_max_down_m_s, max(-g.vel_max_up_m_s, vsp[2]))
        # _velocityControl
        vi = self._vel_int
        vi[2] = min(ONE_G_M_S2, max(-ONE_G_M_S2, vi[2]))
        ve = [vsp[i] - vel[i] for i in range(3)]
        acc = [acc_ff[i] + ve[i] * g.vel_p[i] + vi[i] - self._vel_dot[i] * g.vel_d[i]
               for i in range(3)]
        thr = self._acceleration_control(acc)
        if (thr[2] >= -g.thr_min and ve[2] >= 0.0) or (thr[2] <= -g.thr_max and ve[2] <= 0.0):
            ve[2] = 0.0
        xy = math.hypot(thr[0], thr[1])
        z_max_sq = g.thr_max * g.thr_max - min(xy, g.thr_xy_margin) ** 2
        thr[2] = max(thr[2], -math.sqrt(z_max_sq))
        xy_max_sq = g.thr_max * g.thr_max - thr[2] * thr[2]
        xy_max = math.sqrt(xy_max_sq) if xy_max_sq > 0.0 else 0.0
        if xy > xy_max:
            thr[0], thr[1] = thr[0] / xy * xy_max, thr[1] / xy * xy_max
        # tracking anti-windup horizontally (Rundqwist 1990): during saturation the
        # integrator unsaturates the output
        produced = (thr[0] * ONE_G_M_S2 / self.hover, thr[1] * ONE_G_M_S2 / self.hover)
        limited = produced if acc[0] ** 2 + acc[1] ** 2 > produced[0] ** 2 + produced[1] ** 2 \
            else (acc[0], acc[1])
        arw = 2.0 / g.vel_p[0]
        ve[0] -= arw * (acc[0] - limited[0])
        ve[1] -= arw * (acc[1] - limited[1])
        for i in range(3):
            vi[i] += ve[i] * g.vel_i[i] * dt
        q_d = bodyz_to_attitude((-thr[0], -thr[1], -thr[2]), yaw_sp_rad)
        return AttitudeSetpoint(q_d, math.sqrt(dot(thr, thr)), yawspeed_rad_s,
                                (acc[0], acc[1], acc[2]))

    def _acceleration_control(self, acc: list[float]) -> list[float]:
        # body z from the horizontal acceleration and gravity (MPC_ACC_DECOUPLE 1: the
        # vertical acceleration does not tilt it)
        bz = _normalized((-acc[0], -acc[1], ONE_G_M_S2))
        bz = limit_tilt(bz, self.tilt_max)
        thrust_ned_z = acc[2] * (self.hover / ONE_G_M_S2) - self.hover
        collective = min(thrust_ned_z / bz[2], -self.g.thr_min)
        return [bz[0] * collective, bz[1] * collective, bz[2] * collective]


def _normalized(v: Vec3) -> Vec3:
    n = math.sqrt(dot(v, v))
    return (v[0] / n, v[1] / n, v[2] / n)


def constrain_xy(v0: tuple[float, float], v1: tuple[float, float], vmax: float
                 ) -> tuple[float, float]:
    """``ControlMath::constrainXY``: ``v0 + v1`` within ``vmax``, ``v0`` (the position
    term) kept first and ``v1`` (the feed-forward) cut."""
    s = (v0[0] + v1[0], v0[1] + v1[1])
    n0 = math.hypot(*v0)
    if math.hypot(*s) <= vmax:
        return s
    if n0 >= vmax:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax)
    if math.hypot(v1[0] - v0[0], v1[1] - v0[1]) < 0.001:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax)
    n1 = math.hypot(*v1)
    if n0 < 0.001:
        return (v1[0] / n1 * vmax, v1[1] / n1 * vmax)
    u1 = (v1[0] / n1, v1[1] / n1)
    m = u1[0] * v0[0] + u1[1] * v0[1]
    c = n0 * n0 - vmax * vmax
    k = -m + math.sqrt(m * m - c)
    return (v0[0] + u1[0] * k, v0[1] + u1[1] * k)


def limit_tilt(body_z: Vec3, tilt_max_rad: float) -> Vec3:
    """``ControlMath::limitTilt`` about the world z axis: ``body_z`` turned towards the
    vertical, in its own vertical plane, until its tilt is at most ``tilt_max_rad``."""
    cos_tilt = max(-1.0, min(1.0, body_z[2]))
    angle = min(math.acos(cos_tilt), tilt_max_rad)
    rej = (body_z[0], body_z[1])  # body_z - (body_z . e_z) e_z
    n = math.hypot(*rej)
    if n * n < FLT_EPSILON:
        rej, n = (1.0, 0.0), 1.0
    s = math.sin(angle)
    return (s * rej[0] / n, s * rej[1] / n, math.cos(angle))


def bodyz_to_attitude(body_z: Vec3, yaw_rad: float) -> Quat:
    """``ControlMath::bodyzToAttitude``: the attitude whose body z axis is ``body_z``
    (NED, down through the vehicle) and whose nose points to ``yaw_rad``."""
    if dot(body_z, body_z) < FLT_EPSILON:
        body_z = (0.0, 0.0, 1.0)
    bz = _normalized(body_z)
    y_c = (-math.sin(yaw_rad), math.cos(yaw_rad), 0.0)
    bx = cross(y_c, bz)
    if bz[2] < 0.0:
        bx = (-bx[0], -bx[1], -bx[2])
    if abs(bz[2]) < 1e-6:
        bx = (0.0, 0.0, 1.0)
    bx = _normalized(bx)
    by = cross(bz, bx)
    return q_from_axes(bx, by, bz)


def quaternion_between(src: Vec3, dst: Vec3) -> Quat:
    """``matrix::Quaternion(src, dst)``: the shortest rotation taking ``src`` to ``dst``
    (half-way quaternion; for opposite vectors a half turn about ``src`` crossed with the
    axis of its smallest component)."""
    cr = cross(src, dst)
    d = dot(src, dst)
    if math.sqrt(dot(cr, cr)) < 1e-5 and d < 0.0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            axis = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            axis = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cr = cross(src, axis)
        w = 0.0
    else:
        w = d + math.sqrt(dot(src, src) * dot(dst, dst))
    return q_normalize((w, cr[0], cr[1], cr[2]))


ATTITUDE_DEFAULTS = {  # mc_att_control_params.c:53-66 of PX4 main 752ecd3d1b (PX4 SITL's:
    # MC_ROLL_P / MC_PITCH_P 4.0, read from the binary; older releases had 6.5)
    "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0, "MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0, "MC_PITCHRATE_MAX": 220.0, "MC_YAWRATE_MAX": 200.0,
}


def attitude_control(q: Quat, q_d: Quat, yawspeed_rad_s: float, params: dict[str, float]
                     ) -> Vec3:
    """PX4's ``AttitudeControl::update`` (``mc_att_control``): the body-rate setpoint
    [rad/s] for attitude ``q`` to reach ``q_d``: the tilt first (the reduced attitude that
    only turns the thrust axis), the yaw mixed in by MC_YAW_WEIGHT, the error's
    ``2 imag(q_e)`` times MC_ROLL_P / MC_PITCH_P / MC_YAW_P (yaw P divided by the weight,
    ``setProportionalGain``), the yaw-rate feed-forward about the world z axis, each
    axis limited to MC_*RATE_MAX [deg/s]."""
    yaw_w = min(1.0, max(0.0, params["MC_YAW_WEIGHT"]))
    gain = (params["MC_ROLL_P"], params["MC_PITCH_P"],
            params["MC_YAW_P"] / yaw_w if yaw_w > 1e-4 else params["MC_YAW_P"])
    qd_red = quaternion_between(q_body_z(q), q_body_z(q_d))
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_d
    else:
        qd_red = q_mul(qd_red, q)
    q_mix = q_mul(q_conj(qd_red), q_d)
    if q_mix[0] < 0.0:  # canonicalize
        q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
    mw = max(-1.0, min(1.0, q_mix[0]))
    mz = max(-1.0, min(1.0, q_mix[3]))
    qd = q_mul(qd_red, (math.cos(yaw_w * math.acos(mw)), 0.0, 0.0,
                        math.sin(yaw_w * math.asin(mz))))
    qe = q_mul(q_conj(q), qd)
    k = 2.0 if qe[0] >= 0.0 else -2.0  # 2 qe.canonical().imag()
    ff = q_rotate_inv(q, (0.0, 0.0, yawspeed_rad_s)) if math.isfinite(yawspeed_rad_s) \
        else (0.0, 0.0, 0.0)
    limits = (params["MC_ROLLRATE_MAX"], params["MC_PITCHRATE_MAX"], params["MC_YAWRATE_MAX"])
    out = []
    for i in range(3):
        lim = math.radians(limits[i])
        out.append(max(-lim, min(lim, k * qe[i + 1] * gain[i] + ff[i])))
    return (out[0], out[1], out[2])
