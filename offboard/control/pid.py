"""The PID comparator: PX4's multicopter position and attitude controllers, in SI units.

Table I's "PID" row. It follows PX4 (``src/modules/mc_pos_control/PositionControl``
``_positionControl``, ``_velocityControl``, ``_accelerationControl`` and
``src/modules/mc_att_control/AttitudeControl``) as PX4 runs them for trajectory
setpoints (position, velocity and acceleration feed-forward):

- position P with velocity feed-forward, horizontal speed limited;
- velocity PID with acceleration feed-forward, ``D`` on the measured acceleration,
  vertical integral clamped to ``+-g`` and frozen against thrust limits, horizontal
  tracking anti-reset windup (gain ``2 / P``, Rundqwist 1990) as PX4 does;
- acceleration to thrust: tilt from ``(-a_x, -a_y, g)`` (PX4's decoupled default),
  thrust magnitude from the vertical demand projected on the tilt, vertical thrust
  prioritized over horizontal within ``f_max``;
- attitude: PX4's reduced-attitude P law (roll/pitch first, yaw weighted by
  ``yaw_p / roll_p``) to body rates, plus the yaw-rate feed-forward.

There is no disturbance estimate: the integral term is PID's only answer to drag, wind
and thrust-model error. PX4's own thrust normalisation by hover thrust is expressed
here in newtons through the same thrust model the other controllers use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.attitude import (
    SHAPED_ACCEL_MAX_RAD_S2,
    SHAPED_ACCEL_MIN_RAD_S2,
    CommandLowPass,
    desired_attitude,
    sqrt_controller,
)
from offboard.control.rotation import q_body_z, q_conj, q_mul, q_normalize, q_rotate_inv
from offboard.control.thrust_model import G_M_S2, ThrustModel
from offboard.types import Quat, Reference, Setpoint, Vec3, VehicleState


@dataclass(frozen=True, slots=True)
class PidGains:
    """PX4 parameters in SI; per-axis tuples are (north, east, down) or (roll, pitch, yaw).

    pos_p_per_s: MPC_XY_P / MPC_Z_P (m/s per m).
    vel_p_per_s: MPC_XY_VEL_P_ACC / MPC_Z_VEL_P_ACC (m/s^2 per m/s).
    vel_i_per_s2: MPC_XY_VEL_I_ACC / MPC_Z_VEL_I_ACC (m/s^2 per m).
    vel_d: MPC_XY_VEL_D_ACC / MPC_Z_VEL_D_ACC (m/s^2 per m/s^2).
    max_speed_xy_m_s: MPC_XY_VEL_MAX.
    accel_lpf_hz: low-pass on the measured acceleration (PX4's filtered ``vel_dot``).
    max_tilt_rad: MPC_TILTMAX_AIR.
    min_thrust_fraction: MPC_THR_MIN as a fraction of hover thrust.
    att_p_per_s: MC_ROLL_P, MC_PITCH_P, MC_YAW_P (rad/s per rad).
    max_rate_rad_s: MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX.
    max_accel_rad_s2: the autopilot's limit on its rate target's angular acceleration
        (ArduPilot ATC_ACCEL_*_MAX; inf = none): the attitude P is then shaped by
        ``attitude.sqrt_controller`` as in the tracking law.
    command_lpf_hz: ``attitude.CommandLowPass`` on the thrust vector (Hz; inf = none), as
        in the tracking law: set with a finite ``max_accel_rad_s2``.
    """

    pos_p_per_s: Vec3
    vel_p_per_s: Vec3
    vel_i_per_s2: Vec3
    vel_d: Vec3
    max_speed_xy_m_s: float
    accel_lpf_hz: float
    max_tilt_rad: float
    min_thrust_fraction: float
    att_p_per_s: Vec3
    max_rate_rad_s: Vec3
    max_accel_rad_s2: Vec3 = (math.inf, math.inf, math.inf)
    command_lpf_hz: float = math.inf


def _shortest_rotation(src: Vec3, dst: Vec3) -> Quat:
    """matrix::Quaternion(src, dst): the shortest rotation taking ``src`` to ``dst``."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    d = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and d < 0.0:
        # 180 deg: rotate about any axis perpendicular to src.
        ax = (1.0, 0.0, 0.0) if abs(src[0]) < 0.9 else (0.0, 1.0, 0.0)
        px = src[1] * ax[2] - src[2] * ax[1]
        py = src[2] * ax[0] - src[0] * ax[2]
        pz = src[0] * ax[1] - src[1] * ax[0]
        return q_normalize((0.0, px, py, pz))
    return q_normalize((d + 1.0, cx, cy, cz))


def px4_attitude_rates(
    q: Quat, q_d: Quat, att_p: Vec3, yawspeed_ff_rad_s: float, max_rate: Vec3,
    max_accel: Vec3 = (math.inf, math.inf, math.inf),
) -> Vec3:
    """PX4 ``AttitudeControl::update``: body-rate setpoint (rad/s) from attitude error;
    with a finite ``max_accel`` (rad/s^2) the P term is ``sqrt_controller``-shaped."""
    yaw_w = max(0.0, min(1.0, att_p[2] / att_p[0]))
    qd_red = _shortest_rotation(q_body_z(q), q_body_z(q_d))
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_d
    else:
        qd_red = q_mul(qd_red, q)
    q_mix = q_mul(q_conj(qd_red), q_d)
    if q_mix[0] < 0.0:
        q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
    mw = max(-1.0, min(1.0, q_mix[0]))
    mz = max(-1.0, min(1.0, q_mix[3]))
    qd = q_mul(qd_red, (math.cos(yaw_w * math.acos(mw)), 0.0, 0.0,
                        math.sin(yaw_w * math.asin(mz))))
    qe = q_mul(q_conj(q), qd)
    s = 2.0 if qe[0] >= 0.0 else -2.0
    wz_body = q_rotate_inv(q, (0.0, 0.0, yawspeed_ff_rad_s))
    out = []
    for i in range(3):
        angle = s * qe[i + 1]  # 2 q_e: the angle error about axis i (small-angle)
        if max_accel[i] == math.inf:
            r = angle * att_p[i] + wz_body[i]
        else:
            lim = min(SHAPED_ACCEL_MAX_RAD_S2, max(SHAPED_ACCEL_MIN_RAD_S2, 0.5 * max_accel[i]))
            r = sqrt_controller(angle, att_p[i], lim) + wz_body[i]
        out.append(max(-max_rate[i], min(max_rate[i], r)))
    return (out[0], out[1], out[2])


class PidPositionController:
    """PX4-style position -> velocity -> acceleration -> attitude -> rate cascade."""

    __slots__ = ("mass", "thrust_model", "g", "_vel_int", "_a_f", "_fresh", "_cmd_lpf")

    def __init__(self, mass_kg: float, thrust_model: ThrustModel, gains: PidGains) -> None:
        self.mass = mass_kg
        self.thrust_model = thrust_model
        self.g = gains
        self._cmd_lpf = CommandLowPass(gains.command_lpf_hz)
        self.reset()

    def reset(self) -> None:
        self._vel_int = [0.0, 0.0, 0.0]
        self._a_f = (0.0, 0.0, 0.0)
        self._fresh = True
        self._cmd_lpf.reset()

    def update(self, state: VehicleState, ref: Reference, dt_s: float) -> Setpoint:
        g = self.g
        p, v, a_meas = state.position_m, state.velocity_m_s, state.acceleration_m_s2
        if self._fresh:
            self._a_f = a_meas
            self._fresh = False
        alpha = 1.0 - math.exp(-2.0 * math.pi * g.accel_lpf_hz * dt_s)
        af = self._a_f
        af = (af[0] + alpha * (a_meas[0] - af[0]), af[1] + alpha * (a_meas[1] - af[1]),
              af[2] + alpha * (a_meas[2] - af[2]))
        self._a_f = af
        # _positionControl: velocity setpoint = feed-forward + P, horizontal limited.
        pr, vr, ar = ref.position_m, ref.velocity_m_s, ref.acceleration_m_s2
        vsp = [vr[i] + g.pos_p_per_s[i] * (pr[i] - p[i]) for i in range(3)]
        hs = math.hypot(vsp[0], vsp[1])
        if hs > g.max_speed_xy_m_s:
            k = g.max_speed_xy_m_s / hs
            vsp[0] *= k
            vsp[1] *= k
        # _velocityControl
        vi = self._vel_int
        vi[2] = max(-G_M_S2, min(G_M_S2, vi[2]))
        ve = [vsp[i] - v[i] for i in range(3)]
        acc = [ar[i] + g.vel_p_per_s[i] * ve[i] + vi[i] - g.vel_d[i] * af[i] for i in range(3)]
        # _accelerationControl, in thrust-per-mass units (m/s^2), NED.
        bz = (-acc[0], -acc[1], G_M_S2)
        n = math.sqrt(bz[0] * bz[0] + bz[1] * bz[1] + bz[2] * bz[2])
        bz = (bz[0] / n, bz[1] / n, bz[2] / n)
        bz = _limit_tilt(bz, g.max_tilt_rad)
        thr_min = g.min_thrust_fraction * G_M_S2
        thr_max = self.thrust_model.max_thrust_n / self.mass
        # PX4 clamps to -MPC_THR_MIN; a floor keeps the direction defined if that is 0.
        collective = min((acc[2] - G_M_S2) / bz[2], -max(thr_min, 1e-6))
        thr = [bz[0] * collective, bz[1] * collective, bz[2] * collective]
        # Anti-windup vertical.
        if (thr[2] >= -thr_min and ve[2] >= 0.0) or (thr[2] <= -thr_max and ve[2] <= 0.0):
            ve[2] = 0.0
        # Vertical priority, then horizontal within what is left (PX4 keeps a margin
        # MPC_THR_XY_MARG; this uses 0, all of f_max available to vertical first).
        thr[2] = max(thr[2], -thr_max)
        xy = math.hypot(thr[0], thr[1])
        xy_max = math.sqrt(max(0.0, thr_max * thr_max - thr[2] * thr[2]))
        if xy > xy_max:
            k = xy_max / xy
            thr[0] *= k
            thr[1] *= k
        # Horizontal tracking anti-reset windup.
        arw = 2.0 / g.vel_p_per_s[0]
        ax_p, ay_p = thr[0], thr[1]  # produced horizontal acceleration (thrust/m)
        if acc[0] * acc[0] + acc[1] * acc[1] > ax_p * ax_p + ay_p * ay_p:
            ve[0] -= arw * (acc[0] - ax_p)
            ve[1] -= arw * (acc[1] - ay_p)
        for i in range(3):
            vi[i] += ve[i] * g.vel_i_per_s2[i] * dt_s
        # Thrust vector -> attitude and normalized thrust.
        thr = self._cmd_lpf.update((thr[0], thr[1], thr[2]), dt_s)
        f_per_m = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
        zb = (-thr[0] / f_per_m, -thr[1] / f_per_m, -thr[2] / f_per_m)
        q_d, _, _ = desired_attitude(zb, ref.yaw_rad)
        rates = px4_attitude_rates(state.attitude_q, q_d, g.att_p_per_s, ref.yaw_rate_rad_s,
                                   g.max_rate_rad_s, g.max_accel_rad_s2)
        tm = self.thrust_model
        u = tm.to_normalized(f_per_m * self.mass)
        return Setpoint(state.t_s, rates, u, tm.to_newtons(u), q_d,
                        (acc[0], acc[1], acc[2]), None)


def _limit_tilt(bz: Vec3, max_tilt_rad: float) -> Vec3:
    """ControlMath::limitTilt: rotate ``bz`` toward vertical so its tilt <= the limit."""
    cos_tilt = bz[2]
    if cos_tilt >= math.cos(max_tilt_rad):
        return bz
    h = math.hypot(bz[0], bz[1])
    if h < 1e-9:
        return (0.0, 0.0, 1.0)
    s, c = math.sin(max_tilt_rad), math.cos(max_tilt_rad)
    return (bz[0] / h * s, bz[1] / h * s, c)
