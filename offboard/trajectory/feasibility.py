"""Flight limits and the feasibility check run on a trajectory before anything flies.

A multirotor following a flat-output reference needs the thrust vector
``f / m = g e3 - a`` (NED, ``e3`` pointing down; Mellinger and Kumar 2011, eq. 6): its
angle from the vertical is the tilt the vehicle must hold, and its length times the mass
is the collective thrust it must produce. The check samples the reference every
``dt_s`` and reports each limit it breaks, with when and by how much, so a ground
station can show the operator why a plan was refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.trajectory.base import Trajectory
from offboard.types import Vec3

G_M_S2 = 9.80665
"""Standard gravity [m/s^2] (the same value as the plant and the controller use)."""


@dataclass(frozen=True)
class Limits:
    """Kinematic limits a reference must respect (the profile's ``[limits]`` table).

    Attributes:
        max_speed_m_s: peak speed [m/s], > 0.
        max_accel_m_s2: peak acceleration magnitude [m/s^2], > 0 (gravity excluded).
        max_tilt_deg: peak angle of the thrust direction ``g e3 - a`` from the vertical
            [deg], 0 < max_tilt_deg < 90.
        max_jerk_m_s3: peak jerk magnitude [m/s^3], > 0, or None for no jerk limit.
    """

    max_speed_m_s: float = 15.0
    max_accel_m_s2: float = 20.0
    max_tilt_deg: float = 65.0
    max_jerk_m_s3: float | None = None

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_accel_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} = {value:g} must be > 0")
        if not (0.0 < self.max_tilt_deg < 90.0):
            raise ValueError(f"max_tilt_deg = {self.max_tilt_deg:g} deg must be in 0 .. 90")
        jerk = self.max_jerk_m_s3
        if jerk is not None and not (math.isfinite(jerk) and jerk > 0.0):
            raise ValueError(f"max_jerk_m_s3 = {jerk:g} must be > 0 or None")


def tilt_rad(acceleration_m_s2: Vec3) -> float:
    """Angle [rad] of the specific thrust ``g e3 - a`` (NED) from straight up.

    0 in hover; 90 deg when the vehicle must accelerate downwards at g; up to 180 deg.
    """
    an, ae, ad = acceleration_m_s2
    return math.atan2(math.hypot(an, ae), G_M_S2 - ad)


def check_feasibility(
    trajectory: Trajectory,
    limits: Limits,
    vehicle_max_thrust_n: float | None = None,
    mass_kg: float | None = None,
    dt_s: float = 0.01,
    drag_coefficient_n_s2_m2: float = 0.0,
    thrust_headroom: float = 1.0,
    linear_drag_n_s_m: float = 0.0,
) -> list[str]:
    """The limits ``trajectory`` breaks, one line each; empty when it is feasible.

    Samples ``0, dt_s, ..., duration_s`` (the end included) and compares the peaks of
    speed, acceleration, tilt, jerk (when ``limits.max_jerk_m_s3`` is set) and, when
    both ``vehicle_max_thrust_n`` [N] and ``mass_kg`` [kg] are given, the needed
    thrust-to-weight ratio against ``thrust_headroom * max_thrust / (m g)``: the thrust
    vector ``m (a - g e3) + c |v| v + k v`` (NED) with the quadratic drag
    ``drag_coefficient_n_s2_m2`` and the linear drag ``linear_drag_n_s_m`` (still air;
    PX4's SIH models drag as ``k v`` alone, SIH_KDV), and the fraction of the maximum the mixer
    leaves for the collective when attitude control needs its share. Each line names the
    quantity, its peak, the time of the peak and the limit, e.g.
    ``"peak speed 16.2 m/s at t = 5.30 s > max_speed_m_s = 15 m/s"``; the thrust line
    also says over which stretch of the trajectory it falls short, and by how much.
    """
    if dt_s <= 0.0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s = {dt_s:g} s must be > 0")
    if (vehicle_max_thrust_n is None) != (mass_kg is None):
        raise ValueError("vehicle_max_thrust_n and mass_kg must be given together")
    if vehicle_max_thrust_n is not None and mass_kg is not None:
        if not (vehicle_max_thrust_n > 0.0 and mass_kg > 0.0):
            raise ValueError(
                f"vehicle_max_thrust_n = {vehicle_max_thrust_n:g} N and mass_kg = "
                f"{mass_kg:g} kg must be > 0"
            )
    n = max(1, math.ceil(trajectory.duration_s / dt_s))
    speed = accel = tilt = jerk = thrust = (-1.0, 0.0)  # (peak, time of peak)
    k_drag = drag_coefficient_n_s2_m2 / mass_kg if mass_kg else 0.0
    k_lin = linear_drag_n_s_m / mass_kg if mass_kg else 0.0
    available = (thrust_headroom * vehicle_max_thrust_n / (mass_kg * G_M_S2)
                 if vehicle_max_thrust_n is not None and mass_kg else math.inf)
    short: list[float] = []  # sample times where the thrust falls short
    for i in range(n + 1):
        t = min(i * dt_s, trajectory.duration_s)
        ref = trajectory.sample(t)
        vn, ve, vd = ref.velocity_m_s
        an, ae, ad = ref.acceleration_m_s2
        jn, je, jd = ref.jerk_m_s3
        s = math.sqrt(vn * vn + ve * ve + vd * vd)
        a = math.sqrt(an * an + ae * ae + ad * ad)
        j = math.sqrt(jn * jn + je * je + jd * jd)
        horizontal, vertical = math.hypot(an, ae), G_M_S2 - ad
        angle = math.atan2(horizontal, vertical)
        kd = k_drag * s + k_lin  # drag acceleration per unit velocity [1/s]
        ratio = math.sqrt((an + kd * vn) ** 2 + (ae + kd * ve) ** 2
                          + (ad + kd * vd - G_M_S2) ** 2) / G_M_S2
        if ratio > available:
            short.append(t)
        if s > speed[0]:
            speed = (s, t)
        if a > accel[0]:
            accel = (a, t)
        if angle > tilt[0]:
            tilt = (angle, t)
        if j > jerk[0]:
            jerk = (j, t)
        if ratio > thrust[0]:
            thrust = (ratio, t)

    problems = []
    if speed[0] > limits.max_speed_m_s:
        problems.append(
            f"peak speed {speed[0]:.2f} m/s at t = {speed[1]:.2f} s > max_speed_m_s = "
            f"{limits.max_speed_m_s:g} m/s"
        )
    if accel[0] > limits.max_accel_m_s2:
        problems.append(
            f"peak acceleration {accel[0]:.2f} m/s^2 at t = {accel[1]:.2f} s > "
            f"max_accel_m_s2 = {limits.max_accel_m_s2:g} m/s^2"
        )
    if math.degrees(tilt[0]) > limits.max_tilt_deg:
        problems.append(
            f"peak tilt {math.degrees(tilt[0]):.1f} deg at t = {tilt[1]:.2f} s > "
            f"max_tilt_deg = {limits.max_tilt_deg:g} deg"
        )
    if limits.max_jerk_m_s3 is not None and jerk[0] > limits.max_jerk_m_s3:
        problems.append(
            f"peak jerk {jerk[0]:.2f} m/s^3 at t = {jerk[1]:.2f} s > max_jerk_m_s3 = "
            f"{limits.max_jerk_m_s3:g} m/s^3"
        )
    if vehicle_max_thrust_n is not None and mass_kg is not None:
        if thrust[0] > available:
            drag = (f", drag {drag_coefficient_n_s2_m2:g} N s^2/m^2"
                    if drag_coefficient_n_s2_m2 else "")
            if linear_drag_n_s_m:
                drag += f", linear drag {linear_drag_n_s_m:g} N s/m"
            problems.append(
                f"thrust-to-weight needed {thrust[0]:.2f} at t = {thrust[1]:.2f} s > "
                f"available {available:.2f} (short by {thrust[0] - available:.2f} g over "
                f"t = {short[0]:.2f} .. {short[-1]:.2f} s; max thrust "
                f"{vehicle_max_thrust_n:.3g} N x headroom {thrust_headroom:g}, mass "
                f"{mass_kg:g} kg{drag})"
            )
    return problems
