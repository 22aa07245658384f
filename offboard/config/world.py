"""The simulated world a profile describes, as plain data: wind and sensor errors.

Read by ``offboard.config.profile`` (``[wind]``, ``[sensors]``) and consumed by the
bundled plant (``sitl_plant.physics``) and the lab; the companion never needs the plant to
read a profile. Faults (``[[faults]]``) are in ``offboard.config.faults``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from offboard.types import ZERO3, Vec3


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Noise standard deviations (1 sigma, per axis), outliers and delay."""

    position_noise_m: float = 0.02
    velocity_noise_m_s: float = 0.05
    attitude_noise_rad: float = 0.005  # per axis of a small body-frame rotation
    gyro_noise_rad_s: float = 0.01
    accel_noise_m_s2: float = 0.2
    outlier_probability: float = 0.0  # per sample per sensor
    outlier_scale: float = 10.0  # spike size as a multiple of that sensor's sigma
    delay_s: float = 0.0  # age of every measurement, rounded to whole plant steps
    # Further age of the state the autopilot reports over MAVLink (its scheduler and
    # link), beyond delay_s; the autopilot's own loops use the fresher measurement. In the
    # lab it ages what the outer loop (the companion) sees.
    telemetry_delay_s: float = 0.0
    # The estimate's velocity disagrees with the rate of change of its position: the
    # horizontal velocity reads (1 + velocity_scale_error) times the truth turned by
    # velocity_rotation_rad about NED down (north towards east), plus velocity_bias_m_s
    # (NED). Zero for a consistent estimator; ArduCopter SITL's EKF3 output has about 1 %
    # (mission_profiles/ardupilot_sitl).
    velocity_scale_error: float = 0.0
    velocity_rotation_rad: float = 0.0
    velocity_bias_m_s: Vec3 = ZERO3
    # ... and plus a bias that wanders (a first-order Gauss-Markov process per axis, these
    # stationary stds and correlation times, NED), driven while off the ground, in
    # proportion to the horizontal speed up to velocity_bias_full_speed_m_s (0: at any
    # speed), and decaying over its correlation time when not driven: PX4 SITL's EKF2
    # output in flight reads a velocity 0.1-0.45 m/s off its position's rate, correlated
    # over 2-8 s, in the hovers as much as on the circle, and at rest on the ground before
    # flight its velocity is smooth to 3.4e-3 m/s (measured).
    velocity_bias_walk_m_s: Vec3 = ZERO3  # per axis, NED
    velocity_bias_tau_s: Vec3 = (2.5, 2.5, 2.5)  # per axis, NED
    velocity_bias_full_speed_m_s: float = 0.0
    # The estimate's position wanders off the truth, and its velocity by that error's rate
    # (the whole estimated trajectory is off; the bias above is what velocity and position
    # disagree by): per axis a critically damped second-order Gauss-Markov error, these
    # stationary stds and natural frequencies (NED), driven while off the ground and left
    # to settle on it. PX4 SITL's EKF2 position minus SIH's truth in flight: 4-20 cm north
    # and east, 16-50 cm down, smooth over seconds (mission_profiles/px4_sitl).
    position_wander_m: Vec3 = ZERO3  # per axis, NED
    position_wander_omega_rad_s: Vec3 = (1.0, 1.0, 1.0)  # per axis, NED

    VEC3_LOW = {"velocity_bias_walk_m_s": 0.0, "velocity_bias_tau_s": 1e-3,
                "position_wander_m": 0.0, "position_wander_omega_rad_s": 1e-3}
    """The 3-vectors and the least each of their values may be."""
    SIGNED = ("velocity_scale_error", "velocity_rotation_rad", "velocity_bias_m_s")

    def __post_init__(self) -> None:
        for spec in fields(self):
            value = getattr(self, spec.name)
            if spec.name in self.VEC3_LOW:
                low = self.VEC3_LOW[spec.name]
                if not (len(value) == 3 and all(v >= low for v in value)):
                    raise ValueError(f"SensorConfig.{spec.name} = {value} must be 3 values "
                                     f">= {low:g}")
            elif spec.name not in self.SIGNED and not value >= 0.0:
                raise ValueError(f"SensorConfig.{spec.name} = {value} must be >= 0")
        if not abs(self.velocity_scale_error) < 1.0:
            raise ValueError(f"SensorConfig.velocity_scale_error = {self.velocity_scale_error}"
                             " is out of range (-1 .. 1)")
        if self.outlier_probability > 1.0:
            raise ValueError(
                f"SensorConfig.outlier_probability = {self.outlier_probability} is out of "
                "range (0 .. 1)"
            )



@dataclass(frozen=True, slots=True)
class GustEvent:
    """A discrete "1-cos" gust: ``peak (1 - cos(2 pi (t - start) / duration)) / 2``.

    Zero outside ``start_s .. start_s + duration_s``; reaches ``peak_m_s`` (NED) halfway.
    """

    start_s: float
    duration_s: float
    peak_m_s: Vec3

    def __post_init__(self) -> None:
        if not self.duration_s > 0.0:
            raise ValueError(f"GustEvent.duration_s = {self.duration_s} must be > 0 s")

    def velocity_m_s(self, t_s: float) -> Vec3:
        """The gust's wind velocity at time ``t_s`` [m/s]."""
        phase = (t_s - self.start_s) / self.duration_s
        if not 0.0 < phase < 1.0:
            return ZERO3
        shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
        px, py, pz = self.peak_m_s
        return (shape * px, shape * py, shape * pz)


@dataclass(frozen=True, slots=True)
class WindConfig:
    """Wind description: mean (NED), turbulent gust std per axis, scripted gust events.

    ``gust_std_m_s`` is the stationary standard deviation of each axis of the gust and
    ``gust_time_constant_s`` its correlation time (first-order Gauss-Markov process).
    """

    mean_m_s: Vec3 = ZERO3
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    events: tuple[GustEvent, ...] = ()

    def __post_init__(self) -> None:
        if not self.gust_std_m_s >= 0.0:
            raise ValueError(f"WindConfig.gust_std_m_s = {self.gust_std_m_s} must be >= 0 m/s")
        if not self.gust_time_constant_s > 0.0:
            raise ValueError(
                f"WindConfig.gust_time_constant_s = {self.gust_time_constant_s} must be > 0 s"
            )
