"""Rotor allocation: invert ``G1`` of eq (7), with tilt-prioritized desaturation (Remark 3).

Per-rotor thrusts ``T_i = c_t r_i^2`` give ``[f; tau] = G1 T`` (6)-(7) for PX4's quad-X
numbering (1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW),
``a = l sqrt(2)/2``:

    f     =      T1 + T2 + T3 + T4
    tau_x = a (-T1 + T2 + T3 - T4)
    tau_y = a ( T1 - T2 + T3 - T4)
    tau_z = c_r (T1 + T2 - T3 - T4)

``G1^-1`` is closed-form (each rotor: ``f/4 -+ tau_x/4a -+ tau_y/4a -+ tau_z/4c_r``).

When the rotors cannot produce the demand, priority follows Remark 3: the thrust
direction (roll/pitch) matters most for tracking, heading least. In order:
1. collective thrust is clamped to what four rotors can give;
2. roll/pitch: the collective is shifted (as PX4's sequential desaturation does) by up to
   ``max_thrust_shift`` of the hover-free range to fit them; what still does not fit is
   scaled down uniformly (direction of the roll/pitch torque kept);
3. yaw gets what is left: it is scaled down first and alone.
The rotor-inertia term ``G2 r'`` of (6) is not inverted; it is a yaw torque the rotational
observer (31) absorbs into ``d_l``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.types import Vec3


@dataclass(frozen=True, slots=True)
class RotorGeometry:
    """Attributes:
    arm_length_m: ``l`` of (7), centre to rotor (m).
    thrust_coeff_n_s2_rad2: ``c_t`` (N per (rad/s)^2).
    torque_ratio_m: ``c_r = c_m / c_t`` (m).
    rotor_speed_min_rad_s / rotor_speed_max_rad_s: commanded speed limits (rad/s).
    """

    arm_length_m: float
    thrust_coeff_n_s2_rad2: float
    torque_ratio_m: float
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float


@dataclass(frozen=True, slots=True)
class Allocation:
    """Rotor speed commands (rad/s) and what they produce."""

    rotor_speeds_rad_s: tuple[float, float, float, float]
    thrust_n: float
    torque_n_m: Vec3
    saturated: bool


class Allocator:
    """``(f, tau) -> rotor speeds`` through ``G1^-1`` with priority desaturation.

    Written out per rotor in floats (it runs every inner tick, 1 kHz): rotor ``i``'s
    thrust is ``base + rp_i + yaw_i`` with the roll/pitch part
    ``rp = (-px + py, px - py, px + py, -px - py)`` and the yaw part
    ``(pz, pz, -pz, -pz)``, ``px = tau_x / 4a``, ``py = tau_y / 4a``, ``pz = tau_z / 4c_r``.
    """

    __slots__ = ("geom", "_a4", "_c4", "_a", "_c", "_t_min", "_t_max", "_ct",
                 "max_thrust_shift")

    def __init__(self, geom: RotorGeometry, max_thrust_shift: float = 0.5) -> None:
        self.geom = geom
        a = geom.arm_length_m * math.sqrt(2.0) / 2.0
        self._a4 = 1.0 / (4.0 * a)  # 1 / 4a (1/m): torque about x or y -> rotor thrust
        self._c4 = 1.0 / (4.0 * geom.torque_ratio_m)  # 1 / 4c_r (1/m): yaw torque -> thrust
        self._a = 0.25 / self._a4  # a (m): rotor thrusts -> roll/pitch torque, (7)
        self._c = 0.25 / self._c4  # c_r (m): rotor thrusts -> yaw torque, (7)
        self._ct = geom.thrust_coeff_n_s2_rad2
        self._t_min = self._ct * geom.rotor_speed_min_rad_s**2
        self._t_max = self._ct * geom.rotor_speed_max_rad_s**2
        self.max_thrust_shift = max_thrust_shift

    @property
    def rotor_thrust_limits_n(self) -> tuple[float, float]:
        return self._t_min, self._t_max

    def allocate(self, thrust_n: float, torque_n_m: Vec3) -> Allocation:
        t_min, t_max = self._t_min, self._t_max
        saturated = False
        base = 0.25 * thrust_n
        if base < t_min:
            base, saturated = t_min, True
        elif base > t_max:
            base, saturated = t_max, True
        a4 = self._a4
        px = torque_n_m[0] * a4
        py = torque_n_m[1] * a4
        pz = torque_n_m[2] * self._c4
        rp = (-px + py, px - py, px + py, -px - py)
        sqrt = math.sqrt
        ct = self._ct
        if not saturated:
            # Feasible as demanded (the common case): G1^-1 exactly, yaw included.
            full = (base + rp[0] + pz, base + rp[1] + pz, base + rp[2] - pz, base + rp[3] - pz)
            if min(full) >= t_min and max(full) <= t_max:
                return Allocation(
                    (sqrt(full[0] / ct), sqrt(full[1] / ct), sqrt(full[2] / ct),
                     sqrt(full[3] / ct)),
                    thrust_n, torque_n_m, False)
        # Roll/pitch: shift the collective to fit, within the allowed shift.
        hi = max(rp)
        lo = min(rp)
        over = base + hi - t_max
        under = t_min - (base + lo)
        if over > 0.0 or under > 0.0:
            saturated = True
            span = self.max_thrust_shift * (t_max - t_min)
            if over > 0.0 and under <= 0.0:
                base -= min(over, base + lo - t_min, span)
            elif under > 0.0 and over <= 0.0:
                base += min(under, t_max - (base + hi), span)
            k_rp = _fit_scale(base, rp, t_min, t_max)
            rp = (rp[0] * k_rp, rp[1] * k_rp, rp[2] * k_rp, rp[3] * k_rp)
        t1, t2, t3, t4 = base + rp[0], base + rp[1], base + rp[2], base + rp[3]
        # Yaw gets what is left: one scale on (pz, pz, -pz, -pz).
        k_y = _fit_scale_offsets((t1, t2, t3, t4), (pz, pz, -pz, -pz), t_min, t_max)
        if k_y < 1.0:
            saturated = True
        t1, t2, t3, t4 = t1 + k_y * pz, t2 + k_y * pz, t3 + k_y * -pz, t4 + k_y * -pz
        # Each rotor within its limits.
        t1 = t_min if t1 < t_min else (t_max if t1 > t_max else t1)
        t2 = t_min if t2 < t_min else (t_max if t2 > t_max else t2)
        t3 = t_min if t3 < t_min else (t_max if t3 > t_max else t3)
        t4 = t_min if t4 < t_min else (t_max if t4 > t_max else t4)
        a, c = self._a, self._c
        torque = (a * (-t1 + t2 + t3 - t4), a * (t1 - t2 + t3 - t4), c * (t1 + t2 - t3 - t4))
        return Allocation((sqrt(t1 / ct), sqrt(t2 / ct), sqrt(t3 / ct), sqrt(t4 / ct)),
                          t1 + t2 + t3 + t4, torque, saturated)


def _fit_scale(base: float, delta: tuple[float, ...], lo: float, hi: float) -> float:
    """Largest ``k`` in [0, 1] with ``lo <= base + k delta_i <= hi`` for all i."""
    return _fit_scale_offsets((base,) * len(delta), delta, lo, hi)


def _fit_scale_offsets(base: tuple[float, ...], delta: tuple[float, ...], lo: float,
                       hi: float) -> float:
    """Largest ``k`` in [0, 1] with ``lo <= base_i + k delta_i <= hi`` for all i (``base``
    and ``delta`` of equal length)."""
    k = 1.0
    for b, dl in zip(base, delta, strict=False):  # strict=True costs 0.2 us a call
        if dl > 0.0:
            room = hi - b
            if room < k * dl:
                k = max(0.0, room / dl)
        elif dl < 0.0:
            room = lo - b
            if room > k * dl:
                k = max(0.0, room / dl)
    return k
