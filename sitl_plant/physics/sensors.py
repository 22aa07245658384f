"""Sensor model of the plant: delayed truth plus white noise and occasional outliers.

What the autopilot emulation reports as its state estimate and IMU. The paper's ANESO
(24) is built to smooth exactly these: measurement noise and sporadic peaks. Per sample
and per sensor (position, velocity, attitude, gyro, accelerometer) an outlier happens
with ``outlier_probability`` and adds ``outlier_scale`` times that sensor's sigma, with
a random sign per axis, on top of the noise. An estimator whose velocity disagrees with
its position (``velocity_scale_error``, ``velocity_rotation_rad``, ``velocity_bias_m_s``)
reports ``(1 + s) R(psi) v + b`` for the horizontal velocity ``v`` (vertical: ``v_z +
b_z``) before the noise, and ``b`` may wander (``velocity_bias_walk_m_s``: a first-order
Gauss-Markov process per axis with those stationary stds and ``velocity_bias_tau_s``,
driven only while the plant is off the ground, in proportion to the horizontal speed up
to ``velocity_bias_full_speed_m_s`` (full strength from there; 0: at any speed), and
decaying over ``tau`` when not driven, advanced at each new sample time, from its own
random stream ``[seed, 2]``, so the other draws are the same with or without it).
The reported position may wander off the truth (``position_wander_m``: per axis a
critically damped second-order Gauss-Markov error with those stationary stds and natural
frequencies ``position_wander_omega_rad_s``, driven only off the ground and left to
settle on it, from its own stream ``[seed, 3]``); the velocity carries that error's
rate, so that the estimated trajectory as a whole is off the truth (what the velocity
bias adds is what the estimate's velocity and position disagree by).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from offboard.config.world import SensorConfig
from offboard.types import Quat, Vec3

_BLOCK = 1024  # samples of random numbers drawn per numpy call
_SENSORS = 5  # position, velocity, attitude, gyro, accelerometer; 3 axes each


@dataclass(frozen=True, slots=True)
class Measurement:
    """One noisy sample. ``t_s`` is when the truth was sampled (now minus the delay)."""

    t_s: float
    position_m: Vec3  # NED
    velocity_m_s: Vec3  # NED
    attitude_q: Quat  # body FRD -> NED, unit norm
    gyro_rad_s: Vec3  # body FRD
    accel_body_m_s2: Vec3  # specific force, body FRD
    outlier: bool  # some sensor in this sample carries an outlier (a non-zero spike)


class _Truth(Protocol):
    """The plant quantities the sensors read (see ``QuadrotorPlant``)."""

    @property
    def t_s(self) -> float: ...
    @property
    def position_m(self) -> Vec3: ...
    @property
    def velocity_m_s(self) -> Vec3: ...
    @property
    def attitude_q(self) -> Quat: ...
    @property
    def body_rates_rad_s(self) -> Vec3: ...
    @property
    def specific_force_body_m_s2(self) -> Vec3: ...
    @property
    def on_ground(self) -> bool: ...


def _perturb(q: Quat, rx: float, ry: float, rz: float) -> Quat:
    """q (x) exp([rx, ry, rz] / 2): ``q`` turned by a small body-frame rotation vector."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        dw, s = 1.0, 0.5
    else:
        dw, s = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    dx, dy, dz = s * rx, s * ry, s * rz
    qw, qx, qy, qz = q
    w = qw * dw - qx * dx - qy * dy - qz * dz
    x = qw * dx + qx * dw + qy * dz - qz * dy
    y = qw * dy - qx * dz + qy * dw + qz * dx
    z = qw * dz + qx * dy - qy * dx + qz * dw
    norm = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * norm, x * norm, y * norm, z * norm)


class Sensors:
    """Samples a plant once per step and returns delayed, noisy measurements.

    Call :meth:`record` after every plant step and :meth:`measure` whenever a sample is
    due. The delay is ``round(delay_s / plant_dt_s)`` plant steps; until that many steps
    are recorded, the oldest recorded sample is returned. :meth:`measure_reported` is
    the same, ``round(telemetry_delay_s / plant_dt_s)`` steps older still (what the
    autopilot reports, as opposed to what its own loops use). The random stream is seeded
    by ``[seed, 1]``, independent of the wind's ``[seed, 0]``: same seed -> the same
    measurements for the same truth.
    """

    def __init__(self, config: SensorConfig, seed: int, plant_dt_s: float) -> None:
        if not plant_dt_s > 0.0:
            raise ValueError(f"plant_dt_s = {plant_dt_s} must be > 0 s")
        self.config = config
        self.delay_steps = round(config.delay_s / plant_dt_s)
        self.telemetry_delay_steps = round(config.telemetry_delay_s / plant_dt_s)
        self._buffer: deque[tuple[float, Vec3, Vec3, Quat, Vec3, Vec3, bool]] = deque(
            maxlen=self.delay_steps + self.telemetry_delay_steps + 1
        )
        self._rng = np.random.default_rng([seed, 1])
        self._errors: list[list[float]] = []  # per sample: 15 errors, see _draw_block
        self._outliers: list[bool] = []
        self._sigmas = (
            config.position_noise_m,
            config.velocity_noise_m_s,
            config.attitude_noise_rad,
            config.gyro_noise_rad_s,
            config.accel_noise_m_s2,
        )
        k = 1.0 + config.velocity_scale_error
        psi = config.velocity_rotation_rad
        self._v_gain = (k * math.cos(psi), k * math.sin(psi))  # (1 + s) R(psi), 2 x 2
        self._v_bias = config.velocity_bias_m_s
        self._walk = [0.0, 0.0, 0.0]  # the wandering part of the bias (m/s, NED)
        self._walk_t: float | None = None
        self._walk_rng = (np.random.default_rng([seed, 2])
                          if any(config.velocity_bias_walk_m_s) else None)
        self._drift = [[0.0, 0.0] for _ in range(3)]  # position error (m), its rate (m/s)
        self._drift_t: float | None = None
        self._drift_rng = (np.random.default_rng([seed, 3])
                           if any(config.position_wander_m) else None)

    def record(self, plant: _Truth) -> None:
        """Store the plant's current truth (call once per plant step)."""
        self._buffer.append(
            (
                plant.t_s,
                plant.position_m,
                plant.velocity_m_s,
                plant.attitude_q,
                plant.body_rates_rad_s,
                plant.specific_force_body_m_s2,
                plant.on_ground,
            )
        )

    def measure(self) -> Measurement:
        """The truth recorded ``delay_steps`` steps ago, with noise and outliers."""
        return self._measure(self.delay_steps)

    def measure_reported(self) -> Measurement:
        """The truth recorded ``delay_steps + telemetry_delay_steps`` steps ago, with its
        own noise and outliers (a separate draw from :meth:`measure`'s)."""
        return self._measure(self.delay_steps + self.telemetry_delay_steps)

    def _measure(self, age_steps: int) -> Measurement:
        if not self._buffer:
            raise RuntimeError("Sensors.measure() before any Sensors.record(plant)")
        if not self._errors:
            self._draw_block()
        e = self._errors.pop()
        buf = self._buffer
        t_s, (px, py, pz), (vx, vy, vz), q, (gx, gy, gz), (ax, ay, az), grounded = buf[
            max(0, len(buf) - 1 - age_steps)]
        c, s = self._v_gain
        bx, by, bz = self._v_bias
        if self._walk_rng is not None:
            full = self.config.velocity_bias_full_speed_m_s
            k = (0.0 if grounded else 1.0 if full <= 0.0
                 else min(1.0, math.hypot(vx, vy) / full))
            w = self._wander(t_s, k)
            bx, by, bz = bx + w[0], by + w[1], bz + w[2]
        if self._drift_rng is not None:
            (ex, rx), (ey, ry), (ez, rz) = self._position_wander(t_s, 0.0 if grounded else 1.0)
            px, py, pz = px + ex, py + ey, pz + ez
            bx, by, bz = bx + rx, by + ry, bz + rz
        return Measurement(
            t_s=t_s,
            position_m=(px + e[0], py + e[1], pz + e[2]),
            velocity_m_s=(c * vx - s * vy + bx + e[3], s * vx + c * vy + by + e[4],
                          vz + bz + e[5]),
            attitude_q=_perturb(q, e[6], e[7], e[8]),
            gyro_rad_s=(gx + e[9], gy + e[10], gz + e[11]),
            accel_body_m_s2=(ax + e[12], ay + e[13], az + e[14]),
            outlier=self._outliers.pop(),
        )

    def _wander(self, t_s: float, drive: float) -> list[float]:
        """The wandering bias at sample time ``t_s``: per axis a first-order Gauss-Markov
        process driven in proportion to ``drive`` (0 on the ground, else the speed's fraction
        of full strength), ``b <- phi b + drive sigma sqrt(1 - phi^2) n``, ``phi = exp(-dt /
        tau)`` over the time since the last new sample time, from 0. Driven steadily its std
        is ``drive sigma``; what it holds when the drive stops decays over ``tau``.

        PX4 SITL's EKF2 output wanders so whenever it flies (Dec 22, three 0.5 g circles and
        a 1 g circle with --configure, LOCAL_POSITION_NED's velocity minus the central
        difference of its position over +-40 ms, take-off to landing): std 0.16-0.17 /
        0.30-0.32 / 0.17-0.18 m/s north / east / down, the flights alike, as large in the
        hovers before and after the track as on it (window RMS 0.2-0.46 m/s east); 1/e
        times 3.2-3.8 / 2.6-3.1 / 1.6-1.7 s. Its structure function at 40 / 200 ms is 0.026
        / 0.056, 0.035 / 0.071, 0.031 / 0.078 m/s: the profiles' tau matches its std and its
        200 ms value (tau = 2 sigma^2 0.2 s / SF^2), the roughness that the control loop
        feels. At rest on the ground before flight it is smooth (3.4e-3 m/s)."""
        w = self._walk
        if self._walk_t is None:
            self._walk_t = t_s
        elif t_s > self._walk_t:
            n = self._walk_rng.standard_normal(3)
            dt_s = t_s - self._walk_t
            for i, (sigma, tau) in enumerate(zip(self.config.velocity_bias_walk_m_s,
                                                 self.config.velocity_bias_tau_s, strict=True)):
                phi = math.exp(-dt_s / tau)
                w[i] = phi * w[i] + drive * sigma * math.sqrt(1.0 - phi * phi) * n[i]
            self._walk_t = t_s
        return w

    def _position_wander(self, t_s: float, drive: float) -> list[list[float]]:
        """The position error [m] and its rate [m/s] per axis at sample time ``t_s``:
        ``x'' = -2 w x' - w^2 x + drive q n`` (``n`` white, ``q^2 = 4 sigma^2 w^3``, so that
        driven steadily its std is ``sigma`` and its correlation at lag ``t`` is ``(1 + w
        t) exp(-w t)``), from 0. Over the time since the last new sample time the free
        motion is exact (``exp(A dt)`` of the critically damped pair) and the noise enters
        the rate as an impulse of std ``drive q sqrt(dt)``; spans longer than 20 ms (a
        stall) are taken in 20 ms steps, so that a long gap cannot give one large kick.

        PX4 SITL's EKF2 position minus SIH's truth (PX4's ulog, vehicle_local_position
        against vehicle_local_position_groundtruth, Dec 25, five circles with --configure,
        35-39 s airborne each): std 4.3-11.3 / 7.9-19.5 / 16-50 cm north / east / down,
        correlation 0.92 / 0.80 / 0.58 / 0.39 north at 0.5 / 1 / 2 / 3 s (their mean), a
        structure function of 1.0-1.3 cm at 200 ms north: smooth, as a second-order
        process is and a first-order one is not (mission_profiles/px4_sitl). EKF2's
        velocity error is tied to that error's rate (correlation 0.24-0.30 / 0.34-0.43 /
        0.41-0.62), as it is when the velocity carries the rate and the bias walk adds
        its own (0.33 / 0.31 / 0.62 with the profiles' values), not when it does not (0)."""
        dr = self._drift
        if self._drift_t is None:
            self._drift_t = t_s
            return dr
        span_s = t_s - self._drift_t
        if span_s <= 0.0:
            return dr
        self._drift_t = t_s
        steps = max(1, math.ceil(span_s / 0.02))
        dt_s = span_s / steps
        cfg = self.config
        for _ in range(steps):
            n = self._drift_rng.standard_normal(3)
            for i in range(3):
                sigma, w = cfg.position_wander_m[i], cfg.position_wander_omega_rad_s[i]
                x, v = dr[i]
                v += drive * 2.0 * sigma * w * math.sqrt(w * dt_s) * n[i]
                e, wt = math.exp(-w * dt_s), w * dt_s
                dr[i] = [e * ((1.0 + wt) * x + dt_s * v), e * (-w * wt * x + (1.0 - wt) * v)]
        return dr

    def _draw_block(self) -> None:
        """Draw the errors of the next ``_BLOCK`` samples at once (numpy, vectorised).

        Per sample: 15 normals (noise) and 20 uniforms (5 outlier draws, 15 signs), in
        the order position, velocity, attitude, gyro, accelerometer, x/y/z each.
        """
        normals = self._rng.standard_normal((_BLOCK, 3 * _SENSORS))
        uniforms = self._rng.random((_BLOCK, 4 * _SENSORS))
        sigma = np.repeat(self._sigmas, 3)
        spike_size = self.config.outlier_scale * sigma
        spiked = np.repeat(uniforms[:, :_SENSORS] < self.config.outlier_probability, 3, axis=1)
        signs = np.where(uniforms[:, _SENSORS:] < 0.5, 1.0, -1.0)
        errors = normals * sigma + np.where(spiked, signs * spike_size, 0.0)
        outliers = (spiked & (spike_size > 0.0)).any(axis=1)
        # pop() from the end yields the samples in drawn order
        self._errors = errors[::-1].tolist()
        self._outliers = outliers[::-1].tolist()
