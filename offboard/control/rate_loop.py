"""Inner (rotational) loop: body-rate setpoint -> torque, eqs (30), (31), (35), (36).

Two rate loops share one interface, ``update(gyro, rate_cmd, dt) -> torque``, and are
told what torque the allocation actually produced (``applied(torque)``), which is the
input the observer integrates:

- ``ObserverRateLoop``: the paper's rotational subsystem. The observer (31), an ANESO or a
  linear ESO, estimates the lumped angular acceleration ``d_l`` of (3)-(4) from the gyro
  and the torque the rotors are producing; the law is ``alpha_d = k_w (w_cmd - w)`` (the
  rate part of (35), see ``attitude.py``) and ``tau_d = J (alpha_d - d_l_hat)`` (36).
- ``PidRateLoop``: PX4's multicopter rate controller (``RateControl``) in SI units:
  ``alpha = P e + I + D (-w_dot_filtered) + FF w_cmd``, the integral clamped and frozen
  while the allocation saturates; ``tau = J alpha``. No disturbance estimate.

The observer's input ``J^-1 tau`` in (31) is the allocated torque passed through the
motors' first-order lag (``motor_time_constant_s``, a known part ``f`` of (9)), not the
instantaneous command. Measured here: with the raw command, the 30 ms rotor lag makes
``d_l`` swing at the rate loop's own bandwidth, and ANESO's adaptive dead-zone then
drives a limit cycle whose amplitude feeds the dead-zone level (a dead-zone makes the
loop scale-invariant, so ``d`` growing with ``|y - z|`` is positive feedback): the
aggressive circle diverged for every dead-zone gain tried (Theta_D/Lambda_D 0.2-1). With
the lag modelled both observers improve (linear ESO d_l error 16.9 -> 5.2 rad/s^2) and
ANESO is stable. See README "Findings".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.aneso import Aneso3, ObserverGains
from offboard.types import ZERO3, Vec3


class ObserverRateLoop:
    """Rate loop with ANESO (or linear ESO) compensation, eqs (31) and (36)."""

    __slots__ = ("inertia", "k_w", "observer", "motor_tau_s", "_tau", "_tau_model", "_lag")

    def __init__(
        self, inertia_kg_m2: Vec3, k_w_per_s: Vec3, observer: ObserverGains,
        motor_time_constant_s: float = 0.0,
    ) -> None:
        self.inertia = inertia_kg_m2
        self.k_w = k_w_per_s
        self.observer = Aneso3(observer, input_gain=1.0)
        self.motor_tau_s = motor_time_constant_s
        self._tau = ZERO3
        self._tau_model = ZERO3
        self._lag = (math.nan, math.nan, 0.0)  # (dt_s, tau_s, 1 - exp(-dt_s / tau_s)) last used

    def reset(self, body_rates_rad_s: Vec3 = ZERO3) -> None:
        self.observer.reset(body_rates_rad_s)
        self._tau = ZERO3
        self._tau_model = ZERO3

    @property
    def disturbance_estimate_rad_s2(self) -> Vec3:
        """``d_l_hat`` (rad/s^2)."""
        return self.observer.estimate

    @property
    def model_torque_n_m(self) -> Vec3:
        """The torque the observer took as the rotors' output at the last update (N m)."""
        return self._tau_model

    def applied(self, torque_n_m: Vec3, saturated: bool = False) -> None:
        """The torque the allocation produced for the last command (N m)."""
        self._tau = torque_n_m

    def update(self, gyro_rad_s: Vec3, rate_cmd_rad_s: Vec3, dt_s: float) -> Vec3:
        jx, jy, jz = self.inertia
        tau = self._tau
        motor_tau_s = self.motor_tau_s
        if motor_tau_s > 0.0:
            # Known motor lag: the torque the rotors have reached, first order.
            lag_dt_s, lag_tau_s, a = self._lag
            if lag_dt_s != dt_s or lag_tau_s != motor_tau_s:  # dt is constant: exp once
                a = 1.0 - math.exp(-dt_s / motor_tau_s)
                self._lag = (dt_s, motor_tau_s, a)
            tm = self._tau_model
            tau = (tm[0] + a * (tau[0] - tm[0]), tm[1] + a * (tau[1] - tm[1]),
                   tm[2] + a * (tau[2] - tm[2]))
        self._tau_model = tau
        d = self.observer.update(gyro_rad_s, (tau[0] / jx, tau[1] / jy, tau[2] / jz), dt_s)
        kw = self.k_w
        ax = kw[0] * (rate_cmd_rad_s[0] - gyro_rad_s[0])
        ay = kw[1] * (rate_cmd_rad_s[1] - gyro_rad_s[1])
        az = kw[2] * (rate_cmd_rad_s[2] - gyro_rad_s[2])
        tau = (jx * (ax - d[0]), jy * (ay - d[1]), jz * (az - d[2]))  # (36)
        self._tau = tau
        return tau


@dataclass(frozen=True, slots=True)
class PidRateGains:
    """PX4 ``MC_*RATE_{P,I,D,FF}`` and ``MC_*R_INT_LIM`` in SI, per axis (roll, pitch, yaw).

    p_per_s: rad/s^2 per rad/s of rate error; i_per_s2: rad/s^2 per rad of integrated
    error; d: rad/s^2 per rad/s^2 of measured angular acceleration; ff_per_s: rad/s^2 per
    rad/s of setpoint; integral_limit_rad_s2: clamp of the integral term;
    dgyro_cutoff_hz: low-pass on the differentiated gyro (PX4 IMU_DGYRO_CUTOFF).
    """

    p_per_s: Vec3
    i_per_s2: Vec3
    d: Vec3
    ff_per_s: Vec3
    integral_limit_rad_s2: Vec3
    dgyro_cutoff_hz: float


class PidRateLoop:
    """PX4-style rate PID (``RateControl::update``) producing torque ``J alpha``."""

    __slots__ = ("inertia", "g", "_i", "_prev_gyro", "_wdot", "_saturated")

    def __init__(self, inertia_kg_m2: Vec3, gains: PidRateGains) -> None:
        self.inertia = inertia_kg_m2
        self.g = gains
        self.reset()

    def reset(self, body_rates_rad_s: Vec3 = ZERO3) -> None:
        self._i = [0.0, 0.0, 0.0]
        self._prev_gyro = body_rates_rad_s
        self._wdot = [0.0, 0.0, 0.0]
        self._saturated = False

    @property
    def disturbance_estimate_rad_s2(self) -> None:
        return None

    def applied(self, torque_n_m: Vec3, saturated: bool = False) -> None:
        """Whether the allocation saturated: the integral is frozen while it does."""
        self._saturated = saturated

    def update(self, gyro_rad_s: Vec3, rate_cmd_rad_s: Vec3, dt_s: float) -> Vec3:
        g = self.g
        alpha_lpf = 1.0 - math.exp(-2.0 * math.pi * g.dgyro_cutoff_hz * dt_s)
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            w = gyro_rad_s[i]
            wdot_raw = (w - self._prev_gyro[i]) / dt_s
            self._wdot[i] += alpha_lpf * (wdot_raw - self._wdot[i])
            e = rate_cmd_rad_s[i] - w
            out[i] = (g.p_per_s[i] * e + self._i[i] - g.d[i] * self._wdot[i]
                      + g.ff_per_s[i] * rate_cmd_rad_s[i])
            if not self._saturated:
                lim = g.integral_limit_rad_s2[i]
                self._i[i] = max(-lim, min(lim, self._i[i] + g.i_per_s2[i] * e * dt_s))
        self._prev_gyro = gyro_rad_s
        j = self.inertia
        return (j[0] * out[0], j[1] * out[1], j[2] * out[2])
