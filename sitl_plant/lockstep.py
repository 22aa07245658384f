"""In-process, lockstep closed loop: plant + emulated autopilot inner loop + an outer
position controller, advanced in simulated time (deterministic for a seed).

One plant step of ``1/plant_hz`` (1 kHz default, RK4) per iteration; every
``plant_hz/inner_hz`` steps the autopilot's rate loop runs on the gyro (the paper's
rotational subsystem (30), (31), (36) with ``G1`` allocation, or PX4's rate PID for the
``pid`` row); every ``plant_hz/outer_hz`` steps the position controller runs on the
delayed, noisy state estimate, exactly what the companion would receive over MAVLink.
The autopilot takes normalized thrust as linear thrust (a fraction of the maximum) and
its output stage inverts the thrust curve the motors really have (parameters matching the
airframe); the controller maps it by its own thrust model.

The observers see only measurements. The plant's truth is recorded separately to score:
the lumped disturbances as the observers' models define them,
``d_f = m a - (-f_cmd R e3 + m g e3)`` with ``f_cmd`` the thrust the controller believes
it commanded (24), and ``d_l = w' - J^-1 tau_model`` (31) with ``tau_model`` the torque the
rate loop's observer takes as input (the allocated torque through the motor lag).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from offboard.control.allocation import Allocator, RotorGeometry
from offboard.control.cascade import ControllerConfig, make_position_controller, make_rate_loop
from offboard.control.rotation import q_body_z, q_rotate
from offboard.control.thrust_model import G_M_S2, ThrustModel
from offboard.trajectory import Trajectory
from offboard.types import Vec3, VehicleState
from sitl_plant.physics import (
    QuadrotorPlant,
    SensorConfig,
    Sensors,
    VehicleParams,
    WindConfig,
    WindField,
)


@dataclass(frozen=True)
class LoopRates:
    plant_hz: int = 1000
    inner_hz: int = 1000
    outer_hz: int = 250


@dataclass
class ClosedLoopTrace:
    """Time series of one run; outer-rate arrays ``(N, 3)``, inner-rate ``(M, 3)``."""

    t_s: np.ndarray
    ref_position_m: np.ndarray
    ref_velocity_m_s: np.ndarray
    ref_acceleration_m_s2: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    d_f_true_n: np.ndarray
    d_f_hat_n: np.ndarray | None
    thrust_normalized: np.ndarray
    rate_cmd_rad_s: np.ndarray
    t_inner_s: np.ndarray
    d_l_true_rad_s2: np.ndarray
    d_l_hat_rad_s2: np.ndarray | None
    motor_saturation_fraction: float


def vehicle_thrust_model(vehicle: VehicleParams) -> ThrustModel:
    """A controller's thrust model with the vehicle's true hover thrust (PX4's hover-thrust
    estimator / ArduPilot's MOT_HOVER_LEARN converged)."""
    return ThrustModel(vehicle.mass_kg, vehicle.hover_thrust_linear)


def rotor_geometry(vehicle: VehicleParams) -> RotorGeometry:
    return RotorGeometry(vehicle.arm_length_m, vehicle.thrust_coeff_n_s2_rad2,
                         vehicle.torque_ratio_m, vehicle.rotor_speed_min_rad_s,
                         vehicle.rotor_speed_max_rad_s)


def measured_state(m, gravity: float = G_M_S2) -> VehicleState:
    """VehicleState from a sensor Measurement; acceleration ``R f_body + g e3`` (NED)."""
    a = q_rotate(m.attitude_q, m.accel_body_m_s2)
    return VehicleState(m.t_s, m.position_m, m.velocity_m_s, (a[0], a[1], a[2] + gravity),
                        m.attitude_q, m.gyro_rad_s)


def run_closed_loop(
    controller: str,
    cfg: ControllerConfig,
    vehicle: VehicleParams,
    trajectory: Trajectory,
    wind: WindConfig,
    sensors: SensorConfig,
    seed: int,
    rates: LoopRates | None = None,
    initial_offset_m: Vec3 = (0.0, 0.0, 0.0),
    controller_thrust_model: ThrustModel | None = None,
    progress: Callable[[float], None] | None = None,
    duration_s: float | None = None,
) -> ClosedLoopTrace:
    """Fly ``trajectory`` with ``controller`` and return the trace (see module doc).

    ``duration_s`` cuts the run short (default: the trajectory's duration).
    """
    rates = rates or LoopRates()
    if rates.plant_hz % rates.inner_hz or rates.plant_hz % rates.outer_hz:
        raise ValueError("inner_hz and outer_hz must divide plant_hz")
    dt = 1.0 / rates.plant_hz
    inner_every = rates.plant_hz // rates.inner_hz
    outer_every = rates.plant_hz // rates.outer_hz
    dt_in, dt_out = inner_every * dt, outer_every * dt
    n_steps = int(round((duration_s or trajectory.duration_s) * rates.plant_hz)) + 1

    ref0 = trajectory.sample(0.0)
    p0 = ref0.position_m
    start = (p0[0] + initial_offset_m[0], p0[1] + initial_offset_m[1],
             p0[2] + initial_offset_m[2])
    wind_field = WindField(wind, seed)
    plant = QuadrotorPlant(vehicle, wind_field, dt_s=dt, position_m=start, yaw_rad=ref0.yaw_rad)
    sens = Sensors(sensors, seed, dt)
    sens.record(plant)

    ctrl_tm = controller_thrust_model or vehicle_thrust_model(vehicle)
    max_thrust_n = vehicle.max_thrust_n
    mass = vehicle.mass_kg
    inertia = vehicle.inertia_kg_m2
    pos_ctrl = make_position_controller(controller, cfg, mass, ctrl_tm)
    rate_loop = make_rate_loop(controller, cfg, inertia, vehicle.motor_time_constant_s)
    allocator = Allocator(rotor_geometry(vehicle))
    pos_ctrl.reset()
    rate_loop.reset(plant.body_rates_rad_s)

    out_t, ref_p, ref_v, ref_a, pos, vel, acc, df_true, df_hat, thr, rcmd = (
        [] for _ in range(11))
    in_t, dl_true, dl_hat = [], [], []
    saturated_ticks = 0
    inner_ticks = 0
    rate_cmd: Vec3 = (0.0, 0.0, 0.0)
    u = ctrl_tm.hover_thrust
    f_cmd = ctrl_tm.to_newtons(u)
    rotor_cmd = plant.rotor_speeds_rad_s
    jx, jy, jz = inertia
    estimates_d_l = rate_loop.disturbance_estimate_rad_s2 is not None
    next_progress = 1.0

    for k in range(n_steps):
        t = k * dt
        outer = k % outer_every == 0
        inner = k % inner_every == 0
        if outer or inner:
            meas = sens.measure()
        if outer:
            ref = trajectory.sample(t)
            seen = sens.measure_reported() if sens.telemetry_delay_steps else meas
            sp = pos_ctrl.update(measured_state(seen), ref, dt_out)
            rate_cmd, u = sp.body_rates_rad_s, sp.thrust_normalized
            f_cmd = ctrl_tm.to_newtons(u)
            out_t.append(t)
            ref_p.append(ref.position_m)
            ref_v.append(ref.velocity_m_s)
            ref_a.append(ref.acceleration_m_s2)
            pos.append(plant.position_m)
            vel.append(plant.velocity_m_s)
            q_true = plant.attitude_q
            thr.append(u)
            rcmd.append(rate_cmd)
            if sp.disturbance_force_n is not None:
                df_hat.append(sp.disturbance_force_n)
        if inner:
            tau_cmd = rate_loop.update(meas.gyro_rad_s, rate_cmd, dt_in)
            alloc = allocator.allocate(max_thrust_n * min(1.0, max(0.0, u)), tau_cmd)
            rate_loop.applied(alloc.torque_n_m, alloc.saturated)
            rotor_cmd = alloc.rotor_speeds_rad_s
            inner_ticks += 1
            saturated_ticks += alloc.saturated
            d = rate_loop.disturbance_estimate_rad_s2
            if d is not None:
                dl_hat.append(d)
        wind_field.step(dt)
        plant.step(rotor_cmd)
        sens.record(plant)
        # Truth at time t: the plant's k1-stage derivatives describe the step's start.
        if outer:
            a = plant.acceleration_m_s2
            acc.append(a)
            zb = q_body_z(q_true)
            df_true.append((mass * a[0] + f_cmd * zb[0], mass * a[1] + f_cmd * zb[1],
                            mass * (a[2] - G_M_S2) + f_cmd * zb[2]))
        if inner and estimates_d_l:
            w_dot = plant.angular_acceleration_rad_s2
            tau = rate_loop.model_torque_n_m
            in_t.append(t)
            dl_true.append((w_dot[0] - tau[0] / jx, w_dot[1] - tau[1] / jy,
                            w_dot[2] - tau[2] / jz))
        if progress is not None and t >= next_progress:
            progress(t)
            next_progress += 1.0
        if not math.isfinite(plant.position_m[2]):
            raise FloatingPointError(f"{controller}: plant state diverged at t = {t:.3f} s")

    arr = np.asarray
    return ClosedLoopTrace(
        t_s=arr(out_t), ref_position_m=arr(ref_p), ref_velocity_m_s=arr(ref_v),
        ref_acceleration_m_s2=arr(ref_a), position_m=arr(pos), velocity_m_s=arr(vel),
        acceleration_m_s2=arr(acc), d_f_true_n=arr(df_true),
        d_f_hat_n=arr(df_hat) if df_hat else None, thrust_normalized=arr(thr),
        rate_cmd_rad_s=arr(rcmd), t_inner_s=arr(in_t), d_l_true_rad_s2=arr(dl_true),
        d_l_hat_rad_s2=arr(dl_hat) if dl_hat else None,
        motor_saturation_fraction=saturated_ticks / max(1, inner_ticks),
    )
