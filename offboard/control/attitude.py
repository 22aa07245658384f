"""Desired attitude (27)-(29), flatness feed-forward, and the tilt-prioritized law (32)-(35).

The law (35), ``alpha_d = k_qt q_et + k_qy sgn(q_ew) q_ey + k_w (w_r - w)``, is the
rate loop ``alpha_d = k_w (w_cmd - w)`` around the body-rate setpoint

    w_cmd = w_r + k_w^-1 (k_qt q_et + k_qy sgn(q_ew) q_ey),

which is what the companion sends over MAVLink (SET_ATTITUDE_TARGET body rates): the
autopilot's rate loop supplies ``k_w (w_cmd - w)``. Same law, split at the link.

Two readings of the paper, stated where they are made:
- (32) is written ``q_e = q_d ⊗ q^-1``. With ``q`` rotating body to world (eq (2)),
  the error whose components are body-frame rotations is ``q_e = q^-1 ⊗ q_d``, the
  convention of the paper's reference [25] (Brescianini and D'Andrea, tilt-prioritized
  attitude control), whose decomposition (33) is; that is what is implemented.
- (34) prints ``[0 0 q_ew]``; the yaw error of [25] is ``[0 0 q_ez] / sqrt(q_ew^2 + q_ez^2)``
  (with ``q_ew`` the law would always push yaw one way). ``q_ez`` is implemented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.rotation import q_conj, q_from_axes, q_mul
from offboard.types import Quat, Vec3


@dataclass(frozen=True, slots=True)
class AttitudeGains:
    """Gains of (35). Attributes:
    k_qt_rad_s2: reduced-attitude (roll/pitch) gain ``k_qt`` (rad/s^2 per unit of q_et).
    k_qy_rad_s2: yaw gain ``k_qy`` (rad/s^2 per unit of q_ey).
    k_w_per_s: rate gains ``k_w`` (1/s), roll, pitch, yaw (the rate loop's bandwidth).
    max_rate_rad_s: limits of the body-rate setpoint, roll, pitch, yaw (rad/s).
    max_accel_rad_s2: the autopilot's limit on the angular acceleration of its rate
        target, roll, pitch, yaw (rad/s^2; ArduPilot ``ATC_ACCEL_*_MAX``); infinite when
        the autopilot passes rate setpoints unshaped. When finite, the attitude feedback
        of (35) is shaped by :func:`sqrt_controller` so that it never asks for a rate the
        autopilot cannot reach in time (see :func:`rate_setpoint`).
    command_lpf_hz: cut-off of :class:`CommandLowPass` on the thrust vector of (26), from
        which the attitude command (27)-(29) follows (Hz; inf = none, the paper's law).
        Set with a finite ``max_accel_rad_s2`` (``cascade.for_inner_loop``).
    """

    k_qt_rad_s2: float
    k_qy_rad_s2: float
    k_w_per_s: Vec3
    max_rate_rad_s: Vec3
    max_accel_rad_s2: Vec3 = (math.inf, math.inf, math.inf)
    command_lpf_hz: float = math.inf


def desired_attitude(thrust_dir: Vec3, yaw_rad: float) -> tuple[Quat, Vec3, Vec3]:
    """Eqs (27)-(29): attitude whose body z axis is ``thrust_dir`` with heading ``yaw_rad``.

    ``thrust_dir`` is the unit ``z_Bd`` of (26) (pointing down through the vehicle, NED).
    Returns ``(q_d, x_Bd, y_Bd)``. Near ``z_Bd ⟂ y_Cd`` (pitch of 90 deg) the heading is
    undefined; the previous valid x axis is not tracked here, so callers keep tilt
    below 90 deg (the tilt limit does).
    """
    zx, zy, zz = thrust_dir
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    # y_Cd = (-sin, cos, 0); x_Bd = -(z_Bd x y_Cd) / |.|   (27)
    cx_ = -(zy * 0.0 - zz * cy)
    cy_ = -(zz * -sy - zx * 0.0)
    cz_ = -(zx * cy - zy * -sy)
    n = math.sqrt(cx_ * cx_ + cy_ * cy_ + cz_ * cz_)
    if n < 1e-6:
        raise ValueError("desired thrust direction is horizontal: heading undefined")
    xb = (cx_ / n, cy_ / n, cz_ / n)
    # y_Bd = -x_Bd x z_Bd = z_Bd x x_Bd   (28)
    yb = (zy * xb[2] - zz * xb[1], zz * xb[0] - zx * xb[2], zx * xb[1] - zy * xb[0])
    return q_from_axes(xb, yb, thrust_dir), xb, yb  # (29)


def flatness_rates(
    thrust_n: float, mass_kg: float, jerk: Vec3, yaw_rate_rad_s: float,
    xb: Vec3, yb: Vec3, zb: Vec3, yaw_rad: float,
) -> Vec3:
    """Reference body rates ``w_r`` (rad/s, desired body frame) from the reference jerk.

    Differentiating ``f z_B = m (g e3 - a) + d_f`` (d_f held) gives
    ``f' z_B + f z_B' = -m j`` with ``z_B' = w_y x_B - w_x y_B``, so
    ``w_x = m (j . y_B) / f`` and ``w_y = -m (j . x_B) / f``. Differentiating
    ``x_B . y_C = 0`` with ``y_C' = -psi' x_C`` gives
    ``w_z = (psi' x_B . x_C + w_y z_B . y_C) / (y_B . y_C)``.
    """
    if thrust_n <= 1e-6:
        return (0.0, 0.0, yaw_rate_rad_s)
    k = mass_kg / thrust_n
    wx = k * (jerk[0] * yb[0] + jerk[1] * yb[1] + jerk[2] * yb[2])
    wy = -k * (jerk[0] * xb[0] + jerk[1] * xb[1] + jerk[2] * xb[2])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    yb_yc = -yb[0] * s + yb[1] * c
    if abs(yb_yc) < 1e-6:
        return (wx, wy, yaw_rate_rad_s)
    xb_xc = xb[0] * c + xb[1] * s
    zb_yc = -zb[0] * s + zb[1] * c
    wz = (yaw_rate_rad_s * xb_xc + wy * zb_yc) / yb_yc
    return (wx, wy, wz)


def _reduced_errors(q_e: Quat) -> tuple[float, float, float]:
    """(33)-(34) from a body-frame error quaternion: ``(q_et_x, q_et_y, sgn(q_ew) q_ey)``."""
    w, x, y, z = q_e
    r = math.sqrt(w * w + z * z)
    if r < 1e-9:
        # Upside-down relative to the target: any tilt axis is a shortest path; take x.
        return 1.0, 0.0, 0.0
    inv = 1.0 / r
    q_ey = z * inv if w >= 0.0 else -z * inv  # sgn(q_ew) q_ey of (34)-(35)
    return (w * x - y * z) * inv, (w * y + x * z) * inv, q_ey


def tilt_prioritized_error(q: Quat, q_d: Quat) -> tuple[Vec3, float]:
    """Eqs (32)-(34): the reduced-attitude error ``q_et`` and ``sgn(q_ew) q_ey``.

    Returns ``((q_et_x, q_et_y, 0), sgn(q_ew) * q_ez / sqrt(q_ew^2 + q_ez^2))``. Both are
    invariant to the sign of either quaternion, and ``q_et`` does not depend on the yaw
    of ``q_d`` about its own z axis.
    """
    ex, ey, eyaw = _reduced_errors(q_mul(q_conj(q), q_d))  # (32), body-frame error
    return (ex, ey, 0.0), eyaw


SHAPED_ACCEL_MIN_RAD_S2 = math.radians(40.0)
SHAPED_ACCEL_MAX_RAD_S2 = math.radians(720.0)
"""Bounds of the feedback's deceleration limit, ArduPilot's
``AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN/MAX_RADSS`` (``AC_AttitudeControl.h``)."""


SHAPED_COMMAND_LPF_HZ = 10.0
"""Cut-off of the attitude-command low-pass used when the autopilot slew-limits rate
targets (:class:`CommandLowPass`). Measured on sitl-plant's ArduPilot flavour with
ArduPilot's default 19.2 rad/s^2 (circle_05g, position/velocity noise 0.04 m / 0.1 m/s
white at 250 Hz, twice the plant's default): unfiltered, 92 % of 250 Hz rate-setpoint
steps exceed the slew limit even at the default noise, and at twice it the vehicle
limit-cycles at +-45 deg in hover (RMSE 1.3 m); with 8 or 15 Hz it flies the circle at
0.043 m, and at the default noise 0.025 m either way."""


class CommandLowPass:
    """Critically damped second-order low-pass (two equal first-order stages) on a
    3-vector, for the attitude command when the autopilot shapes rate targets.

    ArduPilot slews its rate target at ``ATC_ACCEL_*_MAX`` (19.2 rad/s^2 by default,
    0.08 rad/s per 4 ms tick). Sensor noise that the position loop turns into tilt
    commands arrives as rate-setpoint steps far beyond that, so the slew limiter is
    saturated nearly all the time and acts as extra lag inside the position loop, which
    then limit-cycles. Filtering the *command* (the thrust vector, before the attitude
    law) removes that noise without putting lag inside the attitude loop; filtering the
    rate setpoint instead was measured to limit-cycle too (+-15 deg). A first sample
    passes through."""

    __slots__ = ("cutoff_hz", "_y1", "_y2")

    def __init__(self, cutoff_hz: float) -> None:
        self.cutoff_hz = cutoff_hz
        self._y1: Vec3 | None = None
        self._y2: Vec3 = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self._y1 = None

    def update(self, x: Vec3, dt_s: float) -> Vec3:
        if not math.isfinite(self.cutoff_hz):
            return x
        y1 = self._y1
        if y1 is None:
            self._y1 = self._y2 = x
            return x
        a = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt_s)
        y1 = (y1[0] + a * (x[0] - y1[0]), y1[1] + a * (x[1] - y1[1]), y1[2] + a * (x[2] - y1[2]))
        y2 = self._y2
        y2 = (y2[0] + a * (y1[0] - y2[0]), y2[1] + a * (y1[1] - y2[1]),
              y2[2] + a * (y1[2] - y2[2]))
        self._y1, self._y2 = y1, y2
        return y2


def sqrt_controller(error: float, p: float, accel_max: float) -> float:
    """ArduPilot's ``sqrt_controller`` (``AP_Math/control.cpp``): ``p * error`` near zero,
    and beyond ``accel_max / p^2`` the rate ``sqrt(2 accel_max (|e| - accel_max / (2 p^2)))``
    from which a deceleration of ``accel_max`` stops exactly at zero error. A P law
    whose rate target is slew-limited (ArduPilot's input shaping) overshoots and, inside
    a loop, limit-cycles; this one does not (the autopilot's own attitude loop uses it)."""
    if not math.isfinite(accel_max) or accel_max <= 0.0 or p <= 0.0:
        return p * error
    linear = accel_max / (p * p)
    if error > linear:
        return math.sqrt(2.0 * accel_max * (error - 0.5 * linear))
    if error < -linear:
        return -math.sqrt(2.0 * accel_max * (-error - 0.5 * linear))
    return p * error


def _shaped(error_q: float, k: float, kw: float, accel_max: float) -> float:
    """The feedback term ``k q_e / k_w`` of (35), shaped when ``accel_max`` is finite: the
    angle is ``2 q_e`` (small-angle), the P gain ``k / (2 k_w)`` rad/s per rad, and the
    deceleration limit half the autopilot's, bounded as ArduPilot bounds its own."""
    if not math.isfinite(accel_max):
        return k * error_q / kw
    lim = min(SHAPED_ACCEL_MAX_RAD_S2, max(SHAPED_ACCEL_MIN_RAD_S2, 0.5 * accel_max))
    return sqrt_controller(2.0 * error_q, 0.5 * k / kw, lim)


_UNSHAPED = (math.inf, math.inf, math.inf)
"""``max_accel_rad_s2`` of an autopilot that passes rate setpoints unshaped."""


def rate_setpoint(q: Quat, q_d: Quat, w_r: Vec3, gains: AttitudeGains) -> Vec3:
    """Body-rate setpoint ``w_cmd`` (rad/s, current body frame) of the factored law (35).

    ``w_r`` is given in the desired body frame and rotated into the current one by the
    error ``q_e`` (equal at zero error). Each axis is limited to ``max_rate_rad_s``.
    Written out in floats (it runs every tick): ``q_e = q^-1 ⊗ q_d`` (32), the reduced
    errors (33)-(34) and ``R(q_e) w_r``. With a finite ``max_accel_rad_s2`` (the
    autopilot shapes rate targets) each feedback term goes through :func:`_shaped`.
    """
    aw, ax, ay, az = q[0], -q[1], -q[2], -q[3]
    bw, bx, by, bz = q_d
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    r = math.sqrt(w * w + z * z)
    if r < 1e-9:
        ex, ey, eyaw = 1.0, 0.0, 0.0
    else:
        inv = 1.0 / r
        ex, ey = (w * x - y * z) * inv, (w * y + x * z) * inv
        eyaw = z * inv if w >= 0.0 else -z * inv
    # R(q_e) w_r = v + 2 w (u x v) + 2 u x (u x v)
    vx, vy, vz = w_r
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    kw = gains.k_w_per_s
    lim = gains.max_rate_rad_s
    kt = gains.k_qt_rad_s2
    am = gains.max_accel_rad_s2
    if am == _UNSHAPED:
        fx, fy, fz = kt * ex / kw[0], kt * ey / kw[1], gains.k_qy_rad_s2 * eyaw / kw[2]
    else:
        fx, fy = _shaped(ex, kt, kw[0], am[0]), _shaped(ey, kt, kw[1], am[1])
        fz = _shaped(eyaw, gains.k_qy_rad_s2, kw[2], am[2])
    wx = vx + w * tx + (y * tz - z * ty) + fx
    wy = vy + w * ty + (z * tx - x * tz) + fy
    wz = vz + w * tz + (x * ty - y * tx) + fz
    lx, ly, lz = lim
    return (
        lx if wx > lx else (-lx if wx < -lx else wx),
        ly if wy > ly else (-ly if wy < -ly else wy),
        lz if wz > lz else (-lz if wz < -lz else wz),
    )
