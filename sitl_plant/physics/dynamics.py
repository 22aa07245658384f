"""Quadrotor rigid-body plant: the paper's eqs (1)-(3), (5)-(8), integrated with fixed-step RK4.

State (17 floats): position and velocity (world NED) [m, m/s], attitude quaternion
(Hamilton ``w, x, y, z``, body FRD -> NED), body rates [rad/s] and four rotor speeds
[rad/s] (PX4 quad-X numbering: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW).

- (1) ``m dv/dt = -f R e3 + m g e3 + d_f`` with ``d_f`` the drag (5) rotated to NED (and
  the ground reaction while in contact).
- (2) ``q_dot = 1/2 q (x) [0, w]``.
- (3) with the full Euler equation: ``J w_dot = tau - w x (J w) - k_w w``; the last term
  is the aerodynamic rotational drag (``angular_damping_n_m_s_rad``), part of ``d_tau``.
- (5) drag in body axes from the air-relative velocity ``R^T (v - wind)``.
- (6)-(8) ``[f; tau] = G1 c_t r^2 + G2 r_dot`` with first-order motors
  ``r_dot = (sat(r_cmd) - r) / tau_m``; the motors are part of the RK4 state. With the
  preset's ``motor_model = "thrust"`` (PX4 SIH) the lag acts on the thrust instead:
  the state holds ``r^2`` and ``d(r^2)/dt = (sat(r_cmd)^2 - r^2) / tau_m``, so each
  rotor's thrust ``c_t r^2`` is a first-order lag of the commanded thrust.
- The ground plane z = 0 (``ground=True``), as the preset's ``ground_contact`` says:
  ``"friction"`` (no penetration, friction, held upright) or ``"sih"`` (PX4 SIH's).

The per-step path is plain float arithmetic on tuples: a numpy call on a 3-vector costs
more than this whole model's arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from offboard.types import ZERO3, Quat, Vec3

from .vehicle import GRAVITY_M_S2, VehicleParams
from .wind import WindField

GROUND_DAMPING_TIME_S = 0.1
"""Time constant [s] with which ground friction stops horizontal motion and yaw rotation."""

_State = Sequence[float]  # the 17 floats described in the module docstring
_Loads = tuple[float, float, float, float, float, float, float]  # f, tau (3), drag NED (3)
_Rhs = Callable[
    [_State, _State, float, Sequence[float], Vec3, Sequence[float]],
    tuple[tuple[float, ...], _Loads],
]
_NO_INCREMENT = (0.0,) * 17


def _make_rhs(params: VehicleParams) -> _Rhs:
    """Build ``rhs(x, k, h, rotor_cmd, wind, efficiency) -> (state_dot, loads)``.

    ``rhs`` evaluates the model at the RK4 stage state ``x + h k``: forming the stage
    inside, on locals, is several times cheaper than building an intermediate tuple.
    The constants are closure variables, which Python reads faster than attributes.
    """
    g = GRAVITY_M_S2
    inv_m = 1.0 / params.mass_kg
    jx, jy, jz = params.inertia_kg_m2
    inv_jx, inv_jy, inv_jz = 1.0 / jx, 1.0 / jy, 1.0 / jz
    c_t = params.thrust_coeff_n_s2_rad2
    arm = params.arm_moment_m
    c_r = params.torque_ratio_m
    j_r = params.rotor_inertia_kg_m2
    inv_tau = 1.0 / params.motor_time_constant_s
    k_x, k_y, k_z = params.drag_coeff_n_s_m
    k_h = params.drag_lift_coeff_n_s2_m2
    k_w = params.angular_damping_n_m_s_rad
    squared = params.motor_model == "thrust"  # the motor state is r^2, its lag on thrust

    def rhs(
        x: _State, k: _State, h: float, cmd: Sequence[float], wind: Vec3, eff: Sequence[float]
    ) -> tuple[tuple[float, ...], _Loads]:
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, r1, r2, r3, r4 = x
        _, _, _, kvx, kvy, kvz, kqw, kqx, kqy, kqz, kwx, kwy, kwz, kr1, kr2, kr3, kr4 = k
        vx, vy, vz = vx + h * kvx, vy + h * kvy, vz + h * kvz
        qw, qx, qy, qz = qw + h * kqw, qx + h * kqx, qy + h * kqy, qz + h * kqz
        wx, wy, wz = wx + h * kwx, wy + h * kwy, wz + h * kwz
        r1, r2, r3, r4 = r1 + h * kr1, r2 + h * kr2, r3 + h * kr3, r4 + h * kr4
        c1, c2, c3, c4 = cmd
        e1, e2, e3, e4 = eff

        # Motors and (6)-(8): per-rotor thrust c_t r^2, scaled by the motor's efficiency.
        # The motor state (r, or r^2 with the lag on thrust) follows its command.
        rd1 = (c1 - r1) * inv_tau
        rd2 = (c2 - r2) * inv_tau
        rd3 = (c3 - r3) * inv_tau
        rd4 = (c4 - r4) * inv_tau
        if squared:
            t1, t2, t3, t4 = e1 * c_t * r1, e2 * c_t * r2, e3 * c_t * r3, e4 * c_t * r4
            # G2's rotor acceleration r_dot = d(r^2)/dt / (2 r)
            spin = 0.0 if j_r == 0.0 else (
                e1 * _half_over_root(rd1, r1) + e2 * _half_over_root(rd2, r2)
                - e3 * _half_over_root(rd3, r3) - e4 * _half_over_root(rd4, r4))
        else:
            t1 = e1 * c_t * r1 * r1
            t2 = e2 * c_t * r2 * r2
            t3 = e3 * c_t * r3 * r3
            t4 = e4 * c_t * r4 * r4
            spin = e1 * rd1 + e2 * rd2 - e3 * rd3 - e4 * rd4
        f = t1 + t2 + t3 + t4
        tau_x = arm * (t2 + t3 - t1 - t4)
        tau_y = arm * (t1 + t3 - t2 - t4)
        tau_z = c_r * (t1 + t2 - t3 - t4) + j_r * spin

        # R(q), body -> NED.
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r11 = 1.0 - 2.0 * (yy + zz)
        r12 = 2.0 * (xy - wz_)
        r13 = 2.0 * (xz + wy_)
        r21 = 2.0 * (xy + wz_)
        r22 = 1.0 - 2.0 * (xx + zz)
        r23 = 2.0 * (yz - wx_)
        r31 = 2.0 * (xz - wy_)
        r32 = 2.0 * (yz + wx_)
        r33 = 1.0 - 2.0 * (xx + yy)

        # (5): drag in body axes from the air-relative velocity, rotated back to NED.
        ax_, ay_, az_ = vx - wind[0], vy - wind[1], vz - wind[2]
        ub = r11 * ax_ + r21 * ay_ + r31 * az_
        vb = r12 * ax_ + r22 * ay_ + r32 * az_
        wb = r13 * ax_ + r23 * ay_ + r33 * az_
        dbx = -k_x * ub
        dby = -k_y * vb
        dbz = -k_z * wb + k_h * (ub * ub + vb * vb)
        dx = r11 * dbx + r12 * dby + r13 * dbz
        dy = r21 * dbx + r22 * dby + r23 * dbz
        dz = r31 * dbx + r32 * dby + r33 * dbz

        state_dot = (
            vx,
            vy,
            vz,
            (dx - f * r13) * inv_m,  # (1)
            (dy - f * r23) * inv_m,
            g + (dz - f * r33) * inv_m,
            -0.5 * (qx * wx + qy * wy + qz * wz),  # (2)
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy + qz * wx - qx * wz),
            0.5 * (qw * wz + qx * wy - qy * wx),
            (tau_x - (jz - jy) * wy * wz - k_w * wx) * inv_jx,  # (3), full Euler
            (tau_y - (jx - jz) * wz * wx - k_w * wy) * inv_jy,
            (tau_z - (jy - jx) * wx * wy - k_w * wz) * inv_jz,
            rd1,
            rd2,
            rd3,
            rd4,
        )
        return state_dot, (f, tau_x, tau_y, tau_z, dx, dy, dz)

    return rhs


def _half_over_root(rate: float, square: float) -> float:
    """``rate / (2 sqrt(square))``: d(r^2)/dt to dr/dt; 0 at a stopped rotor."""
    return 0.5 * rate / math.sqrt(square) if square > 0.0 else 0.0


def _rotate_to_body(q: Quat, v: Vec3) -> Vec3:
    """R(q)^T v: a NED vector in body FRD axes."""
    qw, qx, qy, qz = q
    vx, vy, vz = v
    # v_body = v + 2 s x (s x v + w v) with s = -q_vec (the inverse rotation).
    sx, sy, sz = -qx, -qy, -qz
    cx = sy * vz - sz * vy + qw * vx
    cy = sz * vx - sx * vz + qw * vy
    cz = sx * vy - sy * vx + qw * vz
    return (
        vx + 2.0 * (sy * cz - sz * cy),
        vy + 2.0 * (sz * cx - sx * cz),
        vz + 2.0 * (sx * cy - sy * cx),
    )


def _yaw_only(q: Quat) -> Quat:
    """The rotation about NED down with the same heading as ``q``."""
    qw, qx, qy, qz = q
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))


class QuadrotorPlant:
    """One quadrotor, advanced by :meth:`step` with a fixed RK4 step of ``dt_s``.

    It starts hovering (rotors at the hover speed, level, heading ``yaw_rad``), or, with
    ``ground=True`` and ``position_m`` at or below the ground plane z = 0, resting on it
    with the rotors idling at ``rotor_speed_min_rad_s``.

    The derived quantities (``acceleration_m_s2``, ``angular_acceleration_rad_s2``,
    ``specific_force_body_m_s2``, ``thrust_n``, ``torque_n_m``, ``drag_force_n``,
    ``external_force_n``, ``wind_m_s``) describe the START of the last step (the RK4 stage
    k1, at time ``t_s - dt_s``), or the initial state before the first step; the state
    properties (position, velocity, attitude, rates, rotor speeds) are the end of it.
    In ground contact the two accelerations are the velocity changes over the step
    divided by ``dt_s`` instead, so they include the ground reaction.
    """

    def __init__(
        self,
        params: VehicleParams,
        wind: WindField | None = None,
        dt_s: float = 0.001,
        position_m: Vec3 = ZERO3,
        yaw_rad: float = 0.0,
        ground: bool = False,
    ) -> None:
        if not 0.0 < dt_s <= 0.01:
            raise ValueError(f"dt_s = {dt_s} is out of range (0 .. 0.01 s)")
        self.params = params
        self.dt_s = dt_s
        self._wind = wind
        self._ground = ground
        self._rhs = _make_rhs(params)
        self._r_min = params.rotor_speed_min_rad_s
        self._r_max = params.rotor_speed_max_rad_s
        self._squared = params.motor_model == "thrust"  # motor state r^2 (lag on thrust)
        self._sih_ground = ground and params.ground_contact == "sih"
        # the motor state's bounds: rotor speeds, or their squares
        self._m_min = self._r_min**2 if self._squared else self._r_min
        self._m_max = self._r_max**2 if self._squared else self._r_max
        self._efficiency: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
        self._ground_decay = math.exp(-dt_s / GROUND_DAMPING_TIME_S)
        self._steps = 0
        resting = ground and position_m[2] >= 0.0
        r = self._r_min if resting else params.hover_rotor_speed_rad_s
        q = (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))
        self._x: tuple[float, ...] = ()  # set by set_state
        self.set_state(
            position_m=position_m,
            velocity_m_s=ZERO3,
            attitude_q=q,
            body_rates_rad_s=ZERO3,
            rotor_speeds_rad_s=(r, r, r, r),
        )

    # -- stepping ---------------------------------------------------------------------

    def step(self, rotor_speed_cmd_rad_s: Sequence[float]) -> None:
        """Advance one RK4 step of ``dt_s`` with the rotor speed commands [rad/s] held.

        Commands are clamped to ``[rotor_speed_min_rad_s, rotor_speed_max_rad_s]``; a NaN
        command idles that motor, as an ESC without a valid signal does. The wind is
        sampled at the start of the step and held over it; the plant only reads the
        :class:`WindField`, the caller advances it (``wind.step(dt_s)``) once per step.
        """
        r_min, r_max = self._r_min, self._r_max
        c1, c2, c3, c4 = rotor_speed_cmd_rad_s
        cmd = (
            r_max if c1 > r_max else (c1 if c1 >= r_min else r_min),
            r_max if c2 > r_max else (c2 if c2 >= r_min else r_min),
            r_max if c3 > r_max else (c3 if c3 >= r_min else r_min),
            r_max if c4 > r_max else (c4 if c4 >= r_min else r_min),
        )
        if self._squared:  # the command in the motor state's units
            cmd = (cmd[0] * cmd[0], cmd[1] * cmd[1], cmd[2] * cmd[2], cmd[3] * cmd[3])
        r_min, r_max = self._m_min, self._m_max
        wind = ZERO3 if self._wind is None else self._wind.velocity_m_s(self._steps * self.dt_s)
        rhs, eff, h = self._rhs, self._efficiency, self.dt_s
        half_h, sixth_h = 0.5 * h, h / 6.0

        x0 = self._x
        k1, loads = rhs(x0, _NO_INCREMENT, 0.0, cmd, wind, eff)
        k2, _ = rhs(x0, k1, half_h, cmd, wind, eff)
        k3, _ = rhs(x0, k2, half_h, cmd, wind, eff)
        k4, _ = rhs(x0, k3, h, cmd, wind, eff)
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, r1, r2, r3, r4 = [
            x + sixth_h * (a + 2.0 * (b + c) + d)
            for x, a, b, c, d in zip(x0, k1, k2, k3, k4, strict=True)
        ]

        norm = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        q = (qw * norm, qx * norm, qy * norm, qz * norm)
        # RK4 of the stable linear motor ODE stays inside the command's range; the clamp
        # only removes rounding.
        rotors = (
            r_max if r1 > r_max else (r1 if r1 >= r_min else r_min),
            r_max if r2 > r_max else (r2 if r2 >= r_min else r_min),
            r_max if r3 > r_max else (r3 if r3 >= r_min else r_min),
            r_max if r4 > r_max else (r4 if r4 >= r_min else r_min),
        )

        if self._sih_ground and x0[2] >= 0.0 and k1[5] > 0.0:
            # PX4 SIH's fake ground (sih.cpp equations_of_motion): at or below the plane
            # with the net force pointing down, the ground force cancels every force, and
            # on first contact also the velocity ("the force that will stop the vehicle
            # in one time step"); SIH then integrates the position trapezoidally, so the
            # first contact step still moves half of the old velocity's step. Rotation
            # is not touched.
            if self._on_ground:
                px, py, pz = x0[0], x0[1], x0[2]
            else:
                px, py, pz = (x0[0] + 0.5 * h * x0[3], x0[1] + 0.5 * h * x0[4],
                              x0[2] + 0.5 * h * x0[5])
            vx = vy = vz = 0.0
            self._accel = ((vx - x0[3]) / h, (vy - x0[4]) / h, (vz - x0[5]) / h)
            self._alpha = k1[10:13]
            self._on_ground = True
        elif self._ground and not self._sih_ground and pz >= 0.0:
            # Contact: no penetration, friction stops sliding and yawing, and the landing
            # gear holds the vehicle upright; the accelerations then include the reaction.
            decay = self._ground_decay
            pz, vx, vy, vz = 0.0, decay * vx, decay * vy, min(vz, 0.0)
            q = _yaw_only(q)
            wx, wy, wz = 0.0, 0.0, decay * wz
            self._accel = ((vx - x0[3]) / h, (vy - x0[4]) / h, (vz - x0[5]) / h)
            self._alpha = ((wx - x0[10]) / h, (wy - x0[11]) / h, (wz - x0[12]) / h)
            self._on_ground = True
        else:
            self._accel = k1[3:6]
            self._alpha = k1[10:13]
            self._on_ground = False
        self._x = (px, py, pz, vx, vy, vz, *q, wx, wy, wz, *rotors)
        self._k1_state, self._loads, self._wind_m_s = x0, loads, wind
        self._steps += 1

    def set_state(
        self,
        *,
        position_m: Vec3 | None = None,
        velocity_m_s: Vec3 | None = None,
        attitude_q: Quat | None = None,
        body_rates_rad_s: Vec3 | None = None,
        rotor_speeds_rad_s: Sequence[float] | None = None,
    ) -> None:
        """Place the vehicle: replace the given parts of the state, keep the others.

        The quaternion is normalised and the rotor speeds clamped into their range. With
        the ground enabled, a position at or below z = 0 is placed resting on the plane.
        """
        x = self._x
        position = x[0:3] if position_m is None else tuple(map(float, position_m))
        velocity = x[3:6] if velocity_m_s is None else tuple(map(float, velocity_m_s))
        q = x[6:10] if attitude_q is None else tuple(map(float, attitude_q))
        rates = x[10:13] if body_rates_rad_s is None else tuple(map(float, body_rates_rad_s))
        rotors = x[13:17] if rotor_speeds_rad_s is None else tuple(map(float, rotor_speeds_rad_s))
        if len(position) != 3 or len(velocity) != 3 or len(rates) != 3:
            raise ValueError("position, velocity and body rates need 3 elements")
        if len(q) != 4 or len(rotors) != 4:
            raise ValueError("the attitude quaternion and rotor speeds need 4 elements")
        norm = math.sqrt(sum(c * c for c in q))
        if not norm > 1e-9:
            raise ValueError(f"attitude_q = {q} cannot be normalised")
        q = tuple(c / norm for c in q)
        if rotor_speeds_rad_s is not None:  # given in rad/s; the state may hold r^2
            rotors = tuple(min(max(r, self._r_min), self._r_max) for r in rotors)
            if self._squared:
                rotors = tuple(r * r for r in rotors)
        self._on_ground = self._ground and position[2] >= 0.0
        if self._on_ground:
            position = (position[0], position[1], 0.0)
        self._x = (*position, *velocity, *q, *rates, *rotors)
        self._evaluate_current()

    def _evaluate_current(self) -> None:
        """Set the derived quantities from the current state, rotor commands = speeds."""
        x = self._x
        wind = ZERO3 if self._wind is None else self._wind.velocity_m_s(self.t_s)
        k1, self._loads = self._rhs(x, _NO_INCREMENT, 0.0, x[13:17], wind, self._efficiency)
        self._k1_state, self._wind_m_s = x, wind
        self._accel = ZERO3 if self._on_ground else k1[3:6]
        self._alpha = ZERO3 if self._on_ground else k1[10:13]

    # -- state (end of the last step) -------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time [s]: number of steps times ``dt_s``."""
        return self._steps * self.dt_s

    @property
    def position_m(self) -> Vec3:
        """Position, NED [m]."""
        return self._x[0:3]

    @property
    def velocity_m_s(self) -> Vec3:
        """Velocity, NED [m/s]."""
        return self._x[3:6]

    @property
    def attitude_q(self) -> Quat:
        """Attitude quaternion (w, x, y, z), body FRD -> NED, unit norm."""
        return self._x[6:10]

    @property
    def body_rates_rad_s(self) -> Vec3:
        """Angular velocity w = (p, q, r) in body FRD [rad/s]."""
        return self._x[10:13]

    @property
    def rotor_speeds_rad_s(self) -> tuple[float, float, float, float]:
        """Rotor speeds r_1..r_4 [rad/s], always within the preset's range."""
        if self._squared:
            return tuple(math.sqrt(m) for m in self._x[13:17])
        return self._x[13:17]

    @property
    def on_ground(self) -> bool:
        """True while resting on (or touching) the ground plane; False without ground."""
        return self._on_ground

    # -- derived (start of the last step, see the class docstring) --------------------

    @property
    def acceleration_m_s2(self) -> Vec3:
        """Kinematic acceleration dv/dt, NED [m/s^2]."""
        return self._accel

    @property
    def angular_acceleration_rad_s2(self) -> Vec3:
        """Angular acceleration dw/dt, body FRD [rad/s^2]."""
        return self._alpha

    @property
    def specific_force_body_m_s2(self) -> Vec3:
        """What an ideal accelerometer reads: R^T (a - g e3), body FRD [m/s^2]."""
        ax, ay, az = self._accel
        return _rotate_to_body(self._k1_state[6:10], (ax, ay, az - GRAVITY_M_S2))

    @property
    def thrust_n(self) -> float:
        """Collective rotor thrust f = sum of c_t r_i^2 (times efficiency) [N]."""
        return self._loads[0]

    @property
    def torque_n_m(self) -> Vec3:
        """Rotor torque G1 c_t r^2 + G2 r_dot (rows 2-4 of (6)), body FRD [N m]."""
        return self._loads[1:4]

    @property
    def drag_force_n(self) -> Vec3:
        """Aerodynamic drag d_a of (5), rotated to NED [N]."""
        return self._loads[4:7]

    @property
    def wind_m_s(self) -> Vec3:
        """Wind velocity used over the last step, NED [m/s]."""
        return self._wind_m_s

    @property
    def external_force_n(self) -> Vec3:
        """The true d_f of (1): m a - (-f R e3 + m g e3), NED [N].

        Drag in flight; drag plus the ground reaction in contact.
        """
        m = self.params.mass_kg
        f = self._loads[0]
        ax, ay, az = self._accel
        qw, qx, qy, qz = self._k1_state[6:10]
        thrust_x = -f * 2.0 * (qx * qz + qw * qy)
        thrust_y = -f * 2.0 * (qy * qz - qw * qx)
        thrust_z = -f * (1.0 - 2.0 * (qx * qx + qy * qy))
        return (
            m * ax - thrust_x,
            m * ay - thrust_y,
            m * (az - GRAVITY_M_S2) - thrust_z,
        )

    # -- fault injection --------------------------------------------------------------

    @property
    def motor_efficiency(self) -> tuple[float, float, float, float]:
        """Per-motor effectiveness in 0..1 (1 nominal, 0 failed).

        Scales that rotor's thrust and both of its torques (drag torque and the G2
        spin-up reaction); its speed still follows the command.
        """
        return self._efficiency

    @motor_efficiency.setter
    def motor_efficiency(self, efficiency: Sequence[float]) -> None:
        values = tuple(float(e) for e in efficiency)
        if len(values) != 4 or not all(0.0 <= e <= 1.0 for e in values):
            raise ValueError(f"motor_efficiency = {values} needs 4 values in 0 .. 1")
        self._efficiency = values
