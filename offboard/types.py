"""Plain data passed between the estimator intake, references, controllers and plant.

Frames (DESIGN.md): world NED, body FRD, quaternions Hamilton ``(w, x, y, z)`` rotating
body to world (MAVLink's convention). SI units; the unit is in each field name.

Vectors are tuples of floats, not numpy arrays: the per-tick control path works on
3-element vectors, where a numpy call costs 1-50 us and plain float arithmetic costs
tens of nanoseconds (measured with ``offboard bench``). This module is a leaf: it
imports nothing from the project, so ``offboard.control`` and ``offboard.trajectory``
can both depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
IDENTITY_Q: Quat = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What the controllers see: measured (noisy, delayed) vehicle state.

    ``acceleration_m_s2`` is the kinematic acceleration in NED (gravity removed:
    ``R f_specific + g e3``), as PX4's estimator publishes it.
    """

    t_s: float
    position_m: Vec3
    velocity_m_s: Vec3
    acceleration_m_s2: Vec3
    attitude_q: Quat
    body_rates_rad_s: Vec3
    stamp_s: float | None = None
    """The sample's time on the autopilot's own clock (s since its boot), where ``t_s``
    is that time mapped onto the companion's clock; None where ``t_s`` is the vehicle's
    clock itself (the lab's lockstep loop). See :attr:`vehicle_time_s`."""

    @property
    def vehicle_time_s(self) -> float:
        """The sample's time on the clock the vehicle lives by (s): the autopilot's stamp.
        ``dt`` and the reference's time run on it: an autopilot clock that runs at another
        rate than the companion's (PX4 SITL's SIH world runs 1-2 % slow, and 20-35 % slow
        on a loaded host, measured) is the vehicle's physics' clock."""
        return self.t_s if self.stamp_s is None else self.stamp_s


@dataclass(frozen=True, slots=True)
class Reference:
    """A trajectory sample: flat outputs and their derivatives (NED), and heading."""

    t_s: float
    position_m: Vec3
    velocity_m_s: Vec3 = ZERO3
    acceleration_m_s2: Vec3 = ZERO3
    jerk_m_s3: Vec3 = ZERO3
    snap_m_s4: Vec3 = ZERO3
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    yaw_accel_rad_s2: float = 0.0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What a position controller commands, and the internals worth logging.

    ``body_rates_rad_s`` and ``thrust_normalized`` (0..1) are what goes to the autopilot
    (SET_ATTITUDE_TARGET, type_mask 128: body rates + thrust, attitude ignored).
    """

    t_s: float
    body_rates_rad_s: Vec3
    thrust_normalized: float
    thrust_n: float
    attitude_q: Quat
    accel_cmd_m_s2: Vec3
    disturbance_force_n: Vec3 | None
