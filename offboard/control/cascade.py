"""The three controllers of Table I, assembled from the same parts.

================  =======================================  ============================
name              outer loop (companion, 250 Hz)           inner loop (autopilot, 1 kHz)
================  =======================================  ============================
``pid``           PX4 position/velocity/attitude cascade   PX4 rate PID
``tc_eso``        (24)-(35) with the linear ESO            (31), (36) with linear ESO
``proposed``      (24)-(35) with ANESO                     (31), (36) with ANESO
================  =======================================  ============================

``tc_eso`` and ``proposed`` share every gain; the linear ESO is ANESO's observer with the
adaptive saturation and dead-zone switched off (``ObserverGains.linear()``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

from offboard.control.aneso import ObserverGains
from offboard.control.attitude import SHAPED_COMMAND_LPF_HZ, AttitudeGains
from offboard.control.pid import PidGains, PidPositionController
from offboard.control.rate_loop import ObserverRateLoop, PidRateGains, PidRateLoop
from offboard.control.thrust_model import ThrustModel
from offboard.control.translational import NO_DRAG, Drag, TrackingController, TrackingGains
from offboard.types import Reference, Setpoint, Vec3, VehicleState

CONTROLLERS = ("pid", "tc_eso", "proposed")


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Every gain of every controller (``offboard/config/defaults/controller.toml``)."""

    tracking: TrackingGains
    attitude: AttitudeGains
    observer_translational: ObserverGains
    observer_rotational: ObserverGains
    pid: PidGains
    pid_rate: PidRateGains


class PositionController(Protocol):
    def reset(self) -> None: ...
    def update(self, state: VehicleState, ref: Reference, dt_s: float) -> Setpoint: ...


class RateLoop(Protocol):
    def reset(self, body_rates_rad_s: Vec3 = ...) -> None: ...
    def applied(self, torque_n_m: Vec3, saturated: bool = False) -> None: ...
    def update(self, gyro_rad_s: Vec3, rate_cmd_rad_s: Vec3, dt_s: float) -> Vec3: ...
    @property
    def disturbance_estimate_rad_s2(self) -> Vec3 | None: ...


def for_inner_loop(cfg: ControllerConfig, max_rate_rad_s: Vec3,
                   max_accel_rad_s2: Vec3) -> ControllerConfig:
    """``cfg`` for an autopilot whose rate loop limits rate targets to ``max_rate_rad_s``
    and their angular acceleration to ``max_accel_rad_s2`` (inf = no limit): the body-rate
    setpoint limits become the smaller of ours and the autopilot's, and the attitude
    feedback is shaped for the acceleration limit (``attitude.sqrt_controller``) and the
    attitude command low-passed (``attitude.CommandLowPass``, ``SHAPED_COMMAND_LPF_HZ``)."""
    att = cfg.attitude
    shaped = any(math.isfinite(a) for a in max_accel_rad_s2)
    lpf = SHAPED_COMMAND_LPF_HZ if shaped else math.inf
    rate = tuple(min(a, b) for a, b in zip(att.max_rate_rad_s, max_rate_rad_s, strict=True))
    pid_rate = tuple(min(a, b) for a, b in zip(cfg.pid.max_rate_rad_s, max_rate_rad_s,
                                                  strict=True))
    return dataclasses.replace(
        cfg, attitude=dataclasses.replace(att, max_rate_rad_s=rate,
                                          max_accel_rad_s2=tuple(max_accel_rad_s2),
                                          command_lpf_hz=lpf),
        pid=dataclasses.replace(cfg.pid, max_rate_rad_s=pid_rate,
                                max_accel_rad_s2=tuple(max_accel_rad_s2), command_lpf_hz=lpf))


def make_position_controller(
    name: str, cfg: ControllerConfig, mass_kg: float, thrust_model: ThrustModel,
    drag: Drag = NO_DRAG,
) -> PositionController:
    """The outer loop of controller ``name`` (one of ``CONTROLLERS``). ``drag``: the
    airframe's known drag, in the observers' model (``tc_eso`` and ``proposed`` alike);
    the PX4-like ``pid`` has no drag model, as PX4's position controller has none."""
    if name == "pid":
        return PidPositionController(mass_kg, thrust_model, cfg.pid)
    obs = _observer(name, cfg.observer_translational)
    return TrackingController(mass_kg, thrust_model, cfg.tracking, cfg.attitude, obs, drag)


def make_rate_loop(
    name: str, cfg: ControllerConfig, inertia_kg_m2: Vec3, motor_time_constant_s: float = 0.0,
) -> RateLoop:
    """The inner loop of controller ``name``."""
    if name == "pid":
        return PidRateLoop(inertia_kg_m2, cfg.pid_rate)
    return ObserverRateLoop(inertia_kg_m2, cfg.attitude.k_w_per_s,
                            _observer(name, cfg.observer_rotational), motor_time_constant_s)


def _observer(name: str, gains: ObserverGains) -> ObserverGains:
    if name == "proposed":
        return gains
    if name == "tc_eso":
        return gains.linear()
    raise ValueError(f"unknown controller {name!r} (allowed: {', '.join(CONTROLLERS)})")
