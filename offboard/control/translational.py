"""Translational loop of the proposed cascade: eqs (24)-(29) and the flatness feed-forward.

One ``update(state, reference, dt)`` per new position sample (250 Hz default):

1. observer (24) on the measured velocity ``y3``, driven by the thrust the vehicle was
   last asked for (normalized thrust mapped to newtons by the thrust model) along the
   measured body z axis: ``-F/m + g e3`` with ``F = f R(q) e3``, and by the airframe's
   drag when it is known (``Drag``: ``D(v) = -(k_lin + c |v|) v``, in the observer's known
   dynamics as (9) allows, so ``z4`` is the rest of ``d_f``; with no drag given the
   observer lumps it, as in the paper). ANESO for ``proposed``, the linear ESO with the
   same ``k3, k4`` for ``tc_eso``. ``d_f_hat = z4 + D(v)`` (N);
2. tracking law (25): ``a_d = k_eta e_eta + k_v e_v + k_a e_a + a_r``, ``e_a`` on the
   measured acceleration after a first-order low-pass (``accel_lpf_hz``);
3. thrust vector (26): ``f_d z_Bd = m (g e3 - a_d) + z4 + D(v_r)`` (the known drag at the
   reference velocity: a feed-forward, the difference to ``D(v)`` acting as damping), the
   tilt of ``z_Bd``
   limited to ``max_tilt_rad`` and ``f_d`` to the thrust model's range; when the
   autopilot slew-limits rate targets (ArduPilot), the vector is first low-passed
   (``attitude.CommandLowPass``: not in the paper, whose inner loop is unshaped);
4. desired attitude (27)-(29) from ``z_Bd`` and the reference heading;
5. reference body rates ``w_r`` from the reference jerk (flatness), and from the rate of
   the known drag at the reference velocity;
6. tilt-prioritized rate setpoint (32)-(35) (``attitude.rate_setpoint``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.aneso import Aneso3, ObserverGains
from offboard.control.attitude import (
    AttitudeGains,
    CommandLowPass,
    desired_attitude,
    flatness_rates,
    rate_setpoint,
)
from offboard.control.rotation import q_body_z
from offboard.control.thrust_model import G_M_S2, ThrustModel
from offboard.types import Reference, Setpoint, Vec3, VehicleState


@dataclass(frozen=True, slots=True)
class Drag:
    """The airframe's known drag (still air): ``D(v) = -(linear_n_s_m + quadratic_n_s2_m2
    |v|) v`` [N], from the companion's ``[airframe]``; zero when unknown."""

    linear_n_s_m: float = 0.0
    quadratic_n_s2_m2: float = 0.0

    def force_n(self, v: Vec3) -> Vec3:
        k = self.linear_n_s_m
        if self.quadratic_n_s2_m2:
            k += self.quadratic_n_s2_m2 * math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        return (-k * v[0], -k * v[1], -k * v[2])

    def rate_n_s(self, v: Vec3, a: Vec3) -> Vec3:
        """``d/dt D(v)`` [N/s] at velocity ``v`` and acceleration ``a``:
        ``-(k + c |v|) a - c (v . a / |v|) v``."""
        k = self.linear_n_s_m
        c = self.quadratic_n_s2_m2
        va = 0.0
        if c:
            speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            k += c * speed
            if speed > 1e-9:
                va = c * (v[0] * a[0] + v[1] * a[1] + v[2] * a[2]) / speed
        return (-k * a[0] - va * v[0], -k * a[1] - va * v[1], -k * a[2] - va * v[2])


NO_DRAG = Drag()


@dataclass(frozen=True, slots=True)
class TrackingGains:
    """Gains of (25) and the limits applied to (26).

    k_eta_per_s2: position gain (m/s^2 per m), north, east, down.
    k_v_per_s: velocity gain (m/s^2 per m/s).
    k_a: acceleration-error gain (dimensionless, m/s^2 per m/s^2), Remark 2.
    accel_lpf_hz: cut-off of the low-pass on the measured acceleration used in ``e_a``.
    max_tilt_rad: largest angle between ``z_Bd`` and straight down.
    min_thrust_fraction: lowest commanded thrust as a fraction of hover thrust.
    """

    k_eta_per_s2: Vec3
    k_v_per_s: Vec3
    k_a: Vec3
    accel_lpf_hz: float
    max_tilt_rad: float
    min_thrust_fraction: float


def limit_thrust_vector(
    tx: float, ty: float, tz: float, max_tilt_rad: float, f_min: float, f_max: float,
) -> tuple[float, float, float, float]:
    """Limit a desired thrust vector ``f z_B`` (NED, down-positive ``tz`` for normal flight).

    Keeps the vertical component and shortens the horizontal one so the tilt from down
    is at most ``max_tilt_rad`` (PX4 ``ControlMath::limitTilt`` keeps the direction in
    the same vertical plane likewise); then clamps the magnitude to ``[f_min, f_max]``.
    Returns ``(f, zx, zy, zz)`` with ``z`` the unit direction.
    """
    # Never point the thrust up: keep a small downward component (also when f_min = 0).
    tz_min = max(1e-3 * f_min, 1e-6)
    if tz < tz_min:
        tz = tz_min
    h = math.sqrt(tx * tx + ty * ty)
    h_max = tz * math.tan(max_tilt_rad)
    if h > h_max:
        k = h_max / h
        tx, ty = tx * k, ty * k
    f = math.sqrt(tx * tx + ty * ty + tz * tz)
    inv = 1.0 / f
    zx, zy, zz = tx * inv, ty * inv, tz * inv
    f = f_min if f < f_min else (f_max if f > f_max else f)
    return f, zx, zy, zz


class TrackingController:
    """The paper's translational loop (``proposed`` with ANESO, ``tc_eso`` with ESO)."""

    __slots__ = (
        "mass", "thrust_model", "gains", "att", "observer", "_a_f", "_f_applied", "_fresh",
        "_cmd_lpf", "drag",
    )

    def __init__(
        self,
        mass_kg: float,
        thrust_model: ThrustModel,
        gains: TrackingGains,
        attitude: AttitudeGains,
        observer: ObserverGains,
        drag: Drag = NO_DRAG,
    ) -> None:
        self.mass = mass_kg
        self.drag = drag
        self.thrust_model = thrust_model
        self.gains = gains
        self.att = attitude
        self.observer = Aneso3(observer, input_gain=1.0 / mass_kg)
        self._cmd_lpf = CommandLowPass(attitude.command_lpf_hz)
        self.reset()

    def reset(self) -> None:
        self._fresh = True
        self._a_f = (0.0, 0.0, 0.0)
        self._f_applied = self.mass * G_M_S2
        self._cmd_lpf.reset()

    def update(self, state: VehicleState, ref: Reference, dt_s: float) -> Setpoint:
        m = self.mass
        g = self.gains
        q = state.attitude_q
        v = state.velocity_m_s
        a_meas = state.acceleration_m_s2
        if self._fresh:
            self.observer.reset(v)
            self._a_f = a_meas
            self._fresh = False
        # (24): the input term -F/m + g e3 with the thrust last sent, and the known drag.
        zb = q_body_z(q)
        k = -self._f_applied / m
        known = self.drag is not NO_DRAG
        dm = self.drag.force_n(v) if known else (0.0, 0.0, 0.0)
        inv_m = 1.0 / m
        z4 = self.observer.update(v, (k * zb[0] + dm[0] * inv_m, k * zb[1] + dm[1] * inv_m,
                                      k * zb[2] + G_M_S2 + dm[2] * inv_m), dt_s)
        if known:
            dr = self.drag.force_n(ref.velocity_m_s)
            comp = (z4[0] + dr[0], z4[1] + dr[1], z4[2] + dr[2])  # what (26) compensates
            d_f = (z4[0] + dm[0], z4[1] + dm[1], z4[2] + dm[2])  # the lumped estimate
        else:
            comp = d_f = z4
        # Low-pass the measured acceleration for e_a.
        alpha = 1.0 - math.exp(-2.0 * math.pi * g.accel_lpf_hz * dt_s)
        af = self._a_f
        af = (af[0] + alpha * (a_meas[0] - af[0]), af[1] + alpha * (a_meas[1] - af[1]),
              af[2] + alpha * (a_meas[2] - af[2]))
        self._a_f = af
        # (25)
        p, pr, vr, ar = state.position_m, ref.position_m, ref.velocity_m_s, ref.acceleration_m_s2
        ke, kv, ka = g.k_eta_per_s2, g.k_v_per_s, g.k_a
        adx = ke[0] * (pr[0] - p[0]) + kv[0] * (vr[0] - v[0]) + ka[0] * (ar[0] - af[0]) + ar[0]
        ady = ke[1] * (pr[1] - p[1]) + kv[1] * (vr[1] - v[1]) + ka[1] * (ar[1] - af[1]) + ar[1]
        adz = ke[2] * (pr[2] - p[2]) + kv[2] * (vr[2] - v[2]) + ka[2] * (ar[2] - af[2]) + ar[2]
        # (26)
        tm = self.thrust_model
        f_min = g.min_thrust_fraction * m * G_M_S2
        tx, ty, tz = self._cmd_lpf.update(
            (-m * adx + comp[0], -m * ady + comp[1], m * (G_M_S2 - adz) + comp[2]), dt_s)
        f_d, zx, zy, zz = limit_thrust_vector(tx, ty, tz, g.max_tilt_rad, f_min, tm.max_thrust_n)
        z_bd = (zx, zy, zz)
        q_d, xb, yb = desired_attitude(z_bd, ref.yaw_rad)  # (27)-(29)
        jerk = ref.jerk_m_s3
        if known:
            # (26) holds D(v_r), which turns with the reference's acceleration: its rate
            # belongs in the feed-forward as the jerk's does (f z_B' = -m j + D(v_r)').
            # On SIH's 0.5 g circle (1 N s/m, 7 m/s) it is 4.9 N/s beside m j's 3.4:
            # without it the circle was flown 2.5 cm inside (on real PX4 SITL and on the
            # plant alike; plant RMSE 0.021 -> 0.013 m).
            dd = self.drag.rate_n_s(vr, ar)
            jerk = (jerk[0] - dd[0] * inv_m, jerk[1] - dd[1] * inv_m, jerk[2] - dd[2] * inv_m)
        w_r = flatness_rates(f_d, m, jerk, ref.yaw_rate_rad_s, xb, yb, z_bd, ref.yaw_rad)
        w_cmd = rate_setpoint(q, q_d, w_r, self.att)  # (32)-(35)
        u = tm.to_normalized(f_d)
        self._f_applied = tm.to_newtons(u)
        return Setpoint(state.t_s, w_cmd, u, self._f_applied, q_d, (adx, ady, adz), d_f)
