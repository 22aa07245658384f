"""PX4's own multicopter attitude autotune (``mc_autotune_attitude_control``) flown over
MAVLink from a ground-station link, and the rate-loop response the gains give.

    python tools/px4_autotune.py --instance 3 --rise-time-s 0.10 --measure \\
        --json out/autotune.json --toml out/autotune.toml
    python tools/px4_autotune.py --connect udpout://192.168.1.10:14550 --bind 0.0.0.0:14560 ...
    python tools/px4_autotune.py --instance 3 --measure-only     # the gains PX4 has now

What it does, as a PX4 user would with QGroundControl but without RC:

1. Connects (``--instance N``: PX4 SITL's GCS link, ``udpout://127.0.0.1:18570+N`` from
   the fixed local port ``127.0.0.1:14560+N``: a PX4 UDP link answers only the first
   address it hears from, ``mavlink_receiver.cpp``, so the tool keeps one local port),
   waits for PX4's estimator as the companion does (``offboard.companion.readiness``).
2. Makes sure the autotune module runs: PX4 starts it at boot only when ``MC_AT_EN`` is
   1 (``ROMFS/px4fmu_common/init.d/rc.mc_apps``; PX4 SITL's ``rcS`` sets that default);
   otherwise the tool starts it through the MAVLink shell (SERIAL_CONTROL, as QGC's
   console): ``mc_autotune_attitude_control start``.
3. Sets ``MC_AT_RISE_TIME`` (desired closed-loop rate rise time, s), ``MC_AT_APPLY`` 1
   (apply after disarm) and optionally ``MC_AT_SYSID_AMP``; takes off with PX4's
   MAV_CMD_NAV_TAKEOFF to ``--height-m`` (PX4 then holds in AUTO.LOITER, where
   ``mc_att_control`` adds the module's injected rate steps to its own setpoint).
4. Starts the tune with MAV_CMD_DO_AUTOTUNE_ENABLE and re-sends it every second, as QGC
   does: PX4 answers each with COMMAND_ACK IN_PROGRESS and a progress that names the
   state (``mavlink_receiver.cpp``: 0 init, 20 roll, 40 pitch, 60 yaw, 80 verification,
   95 wait for disarm, 100 complete = ACCEPTED, FAILED). This build streams no
   AUTOTUNE status message and sends no STATUSTEXT for it; the tool also reads the
   module's uORB status (``listener autotune_attitude_control_status``, MAVLink shell)
   at each axis change for the identified standard-form gains (kc, ki, kd, att_p).
   The module fails an axis that has not converged within 20 s, or when the sticks move.
5. At 95 % (gains verified, waiting for disarm) it lands with PX4's LAND and waits for
   the disarm; PX4 then writes the gains (``saveGainsToParams``, parallel form:
   P = kc, I = kc ki, D = kc kd, K = 1, attitude P = 1 / (60 deg kc) clamped 2..6.5;
   yaw tuned for a 0.2 s rise time whatever MC_AT_RISE_TIME says) and, 2 s later,
   resets MC_AT_START to 0. The tool waits for that, reads the gains and prints them
   (``--json``, ``--toml``: a ``[px4_params]`` table).
6. ``--measure`` (or ``--measure-only``: no tune, the gains PX4 has, e.g. its defaults
   or ``--set`` ones): takes off again and, in OFFBOARD, sends body rate + thrust
   setpoints (SET_ATTITUDE_TARGET, type_mask 128, one per ATTITUDE_QUATERNION at
   ``--rate-hz``) with roll, then pitch, rate doublets: 3 short ones (``--doublet-rad-s``
   for 0.15 s each way) and 3 long ones (0.8 of it, 0.3 s each way, whose halves
   settle), around PX4's own hover thrust, open loop during each doublet and a weak
   level/heading/height hold between them; HOLD between the axes, then LAND. The
   measured body rate (ATTITUDE_QUATERNION: PX4's filtered ``vehicle_angular_velocity``,
   what its rate loop and a companion see; HIGHRES_IMU's gyro too) is fitted to the
   setpoint as a pure delay + first-order lag (``fit_delay_lag``, unit gain and free
   gain) and as a delay + second-order lag (``fit_delay_second_order``: wn, zeta, and
   the rise time, overshoot, resonance peak and lag at 1/2/4 Hz they imply); the long
   doublets' halves, averaged, give the measured 10-90 % rise time and overshoot
   (``step_metrics``); SERVO_OUTPUT_RAW shows whether a motor sits at PWM_MIN/MAX.
   ``--record DIR`` keeps the raw records, ``--analyse DIR`` fits them again.

Everything in the fit is PX4's own time (its stamps). A setpoint is computed and sent in
the receive path on each ATTITUDE_QUATERNION, as the companion does, and is placed at
that sample's stamp; the doublets are timed by the stamps too. PX4 SITL runs in
lockstep with SIH and, on a loaded host, slower than real time (0.55-0.99x measured on a
shared 2-core machine, ``px4_time_per_host_s``): a program timed by the host's clock
would be squeezed in PX4's time and a host-clock fit would read the stalls as delay. The
fitted delay therefore includes the round trip PX4 -> tool -> PX4 (``round_trip_ms``,
bounded from PX4's ATTITUDE_TARGET echo of each setpoint: one 4 ms SIH step).

Measured on PX4 SITL's SIH quad X (Dec 2026, one fresh start per tune): PX4's autotune
converges and verifies down to MC_AT_RISE_TIME 0.04 s and refuses 0.03 s (roll kd
-0.00106 < 0); it sets D to ~0 at every rise time (SYSID_AMP 0.7), so the faster the
tune the less damped the loop: zeta 0.50 (0.14 s), 0.40 (0.10 s), 0.32 (0.07 s), 0.24
(0.04 s) against 0.69 with PX4's defaults (delay + second-order fits of the doublets).

Stops with an error (exit code 1) naming what it waited for: no heartbeat, estimator not
ready, refused commands (with PX4's reasons), autotune FAILED or stalled, timeouts; once
airborne any error or Ctrl-C lands the vehicle with PX4's LAND first. Uses the project's
MAVLink stack (``offboard.mavlink``, ``offboard.companion.vehicle``), not mavutil.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.readiness import estimator_waits
from offboard.companion.vehicle import (
    CommandError,
    VehicleSession,
    texts_since,
)
from offboard.mavlink import open_link
from offboard.mavlink.dialect import Flavor, Mode
from offboard.mavlink.transport import UdpLink
from offboard.mavlink.url import Scheme, parse_url

# -- what PX4 defines ---------------------------------------------------------------------

AXES = ("ROLL", "PITCH", "YAW")
GAIN_PARAMS = tuple(f"MC_{a}RATE_{g}" for a in AXES for g in ("P", "I", "D", "K", "FF")) + (
    "MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P")
"""What ``saveGainsToParams`` writes (all but *_FF, read for completeness)."""
AUTOTUNE_PARAMS = ("MC_AT_EN", "MC_AT_START", "MC_AT_APPLY", "MC_AT_RISE_TIME", "MC_AT_SYSID_AMP")

# Numbers from pymavlink's generated dialect, not typed in.
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_DO_AUTOTUNE_ENABLE = mavlink.MAV_CMD_DO_AUTOTUNE_ENABLE  # 212
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_FAILED = mavlink.MAV_RESULT_FAILED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAV_TYPE_GCS = mavlink.MAV_TYPE_GCS
MAV_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = mavlink.MAV_STATE_ACTIVE
SERIAL_CONTROL_DEV_SHELL = mavlink.SERIAL_CONTROL_DEV_SHELL
SERIAL_SHELL_FLAGS = mavlink.SERIAL_CONTROL_FLAG_RESPOND | mavlink.SERIAL_CONTROL_FLAG_EXCLUSIVE

# COMMAND_ACK.progress of MAV_CMD_DO_AUTOTUNE_ENABLE -> the module's state
# (mavlink_receiver.cpp, MAV_CMD_DO_AUTOTUNE_ENABLE).
PROGRESS_PHASE = {0: "init", 20: "roll", 40: "pitch", 60: "yaw", 80: "verification",
                  85: "apply", 90: "test", 95: "wait_for_disarm", 100: "complete"}
WAIT_FOR_DISARM = 95
MODULE_STATES = {0: "idle", 1: "init", 2: "roll", 3: "roll_pause", 4: "pitch", 5: "pitch_pause",
                 6: "yaw", 7: "yaw_pause", 8: "verification", 9: "apply", 10: "test",
                 11: "complete", 12: "fail", 13: "wait_for_disarm"}
"""autotune_attitude_control_status.state (``msg/AutotuneAttitudeControlStatus.msg``)."""
INIT_STALL_S = 20.0  # the module needs ~1000 torque setpoints (4 s at 250 Hz) to start

STREAMS_HZ = {  # message id: rate (Hz) on the tool's link
    1: 2.0,      # SYS_STATUS
    24: 2.0,     # GPS_RAW_INT
    230: 2.0,    # ESTIMATOR_STATUS
    245: 5.0,    # EXTENDED_SYS_STATE
    33: 10.0,    # GLOBAL_POSITION_INT (AMSL altitude for the take-off)
    32: 50.0,    # LOCAL_POSITION_NED
    31: 50.0,    # ATTITUDE_QUATERNION
}
MEASURE_STREAMS_HZ = {31: 250.0, 32: 125.0, 105: 250.0, 36: 250.0, 83: 250.0}
# ATTITUDE_QUATERNION, LOCAL_POSITION_NED, HIGHRES_IMU, SERVO_OUTPUT_RAW, ATTITUDE_TARGET

LONG_HALF_MIN_S = 0.25  # a doublet with halves this long is a "long" one (step metrics)
PWM_MIN_US = 1000  # PWM_MAIN_MIN/MAX defaults: SERVO_OUTPUT_RAW at a limit = saturated
PWM_MAX_US = 2000
PWM_SAT_MARGIN_US = 5


class AutotuneError(RuntimeError):
    """The tune or the flight could not go on; the message says what and why."""


# -- pure logic: gains, fits, metrics ----------------------------------------------------


IDENT_SHOWN = ("kc", "ki", "kd", "att_p", "fitness")
_NUMBER = r"-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_listener(text: str) -> dict:
    """The fields of one ``listener TOPIC`` printout: ``name: number`` as float,
    ``name: [n, n, ...]`` as a list of floats (other lines ignored)."""
    vals: dict = {}
    for m in re.finditer(rf"^\s*(\w+): ({_NUMBER})\s*$", text, re.M):
        vals[m.group(1)] = float(m.group(2))
    for m in re.finditer(r"^\s*(\w+): \[([^\]]*)\]\s*$", text, re.M):
        vals[m.group(1)] = [float(x) for x in re.findall(_NUMBER, m.group(2))]
    return vals


def verification_problems(identified: dict[str, dict]) -> list[str]:
    """Why PX4 would refuse these gains: ``areGainsGood`` (all axes' standard-form kc, ki
    > 0, kd >= 0, att_p > 0; kc < 0.5, ki < 10, kd < 0.1, att_p < 12)."""
    limits = {"kc": (0.0, False, 0.5), "ki": (0.0, False, 10.0), "kd": (0.0, True, 0.1),
              "att_p": (0.0, False, 12.0)}
    out = []
    for axis, g in identified.items():
        for k, (low, low_ok, high) in limits.items():
            v = g.get(k)
            if v is None:
                continue
            if v < low or (v == low and not low_ok):
                out.append(f"{axis} {k} {v:.4g} not {'>=' if low_ok else '>'} {low:g}")
            elif v >= high:
                out.append(f"{axis} {k} {v:.4g} not < {high:g}")
    return out


def autotune_phase(result: int, progress: int) -> str:
    """The module's state from one COMMAND_ACK of MAV_CMD_DO_AUTOTUNE_ENABLE."""
    if result == MAV_RESULT_FAILED:
        return "fail"
    if result == MAV_RESULT_ACCEPTED:
        return "complete"
    if result == MAV_RESULT_IN_PROGRESS:
        return PROGRESS_PHASE.get(progress, f"progress {progress}")
    return f"result {result}"


def standard_form(gains: dict[str, float]) -> dict[str, dict[str, float]]:
    """Per axis, PX4's parallel gains as the autotune designs them (standard form
    u = kc [1 + ki/s + kd s] e, ``saveGainsToParams`` inverted): kc = K P, ki = I / P,
    kd = D / P, and the attitude gain."""
    out = {}
    for axis in AXES:
        p, i, d = (gains.get(f"MC_{axis}RATE_{g}", math.nan) for g in "PID")
        k = gains.get(f"MC_{axis}RATE_K", 1.0)
        out[axis.lower()] = {"kc": k * p, "ki": i / p if p else math.nan,
                             "kd": d / p if p else math.nan,
                             "att_p": gains.get(f"MC_{axis}_P", math.nan)}
    return out


def gains_toml(gains: dict[str, float], comment_lines: Sequence[str] = ()) -> str:
    """A TOML snippet: comments, then ``[px4_params]`` with one ``NAME = value`` per gain
    (names sorted as PX4 lists them: rate gains per axis, then the attitude gains)."""
    lines = [f"# {c}" for c in comment_lines]
    lines.append("[px4_params]")
    for name in GAIN_PARAMS:
        if name in gains and math.isfinite(gains[name]):
            lines.append(f"{name} = {gains[name]:.6g}")
    return "\n".join(lines) + "\n"


def first_order_grid(u: np.ndarray, dt_s: float, taus_s: np.ndarray) -> np.ndarray:
    """``x`` with ``tau x' = u - x`` for each tau, ``u`` held over each grid step (exact
    discretization), ``x[0] = u[0]``; shape (len(taus), len(u))."""
    a = np.exp(-dt_s / np.asarray(taus_s, float))
    b = 1.0 - a
    x = np.empty((len(a), len(u)))
    prev = np.full(len(a), float(u[0]))
    x[:, 0] = prev
    for n in range(1, len(u)):  # in numpy over the models: 10^4 steps take tens of ms
        prev = a * prev + b * u[n - 1]
        x[:, n] = prev
    return x


def second_order_grid(u: np.ndarray, dt_s: float, wn_rad_s: np.ndarray,
                      zeta: np.ndarray) -> np.ndarray:
    """``y`` of ``y'' + 2 zeta wn y' + wn^2 y = wn^2 u`` for each (wn, zeta) pair, ``u``
    held over each grid step (exact discretization, the matrix exponential and its
    integral as series: ``wn dt`` << 1 here), from rest at ``u[0]``; (len(wn), len(u))."""
    wn, z = np.asarray(wn_rad_s, float), np.asarray(zeta, float)
    m = len(wn)
    adt = np.zeros((m, 2, 2))
    adt[:, 0, 1] = dt_s
    adt[:, 1, 0] = -wn * wn * dt_s
    adt[:, 1, 1] = -2.0 * z * wn * dt_s
    term = np.tile(np.eye(2), (m, 1, 1))
    ad, integral = term.copy(), term * dt_s  # e^(A dt), int_0^dt e^(A s) ds
    for k in range(1, 12):
        term = term @ adt / k
        ad = ad + term
        integral = integral + term * (dt_s / (k + 1))
    b1, b2 = integral[:, 0, 1] * wn * wn, integral[:, 1, 1] * wn * wn
    a11, a12, a21, a22 = ad[:, 0, 0], ad[:, 0, 1], ad[:, 1, 0], ad[:, 1, 1]
    y, v = np.full(m, float(u[0])), np.zeros(m)
    out = np.empty((m, len(u)))
    out[:, 0] = y
    for n in range(1, len(u)):
        y, v = a11 * y + a12 * v + b1 * u[n - 1], a21 * y + a22 * v + b2 * u[n - 1]
        out[:, n] = y
    return out


def _best_delay(x: np.ndarray, t0: float, grid_s: float, y_t: np.ndarray, y_v: np.ndarray,
                max_delay_s: float, free_gain: bool) -> tuple[float, int, float, float]:
    """The delay (on the grid, coarse then fine) and model row of ``x`` (responses on the
    grid from ``t0``) that fit ``y(y_t)`` best: (sse, row, gain, delay_s)."""
    n_grid = x.shape[1]
    yy = float(y_v @ y_v)

    def at(d: float) -> tuple[float, int, float, float]:
        pos = (y_t - d - t0) / grid_s
        i0 = np.clip(np.floor(pos).astype(int), 0, n_grid - 2)
        w = pos - i0
        m = x[:, i0] * (1.0 - w) + x[:, i0 + 1] * w  # (n_models, n_y)
        if free_gain:
            xy, xx = m @ y_v, np.einsum("ij,ij->i", m, m)
            k = np.where(xx > 0, xy / np.where(xx > 0, xx, 1.0), 0.0)
            sse = yy - k * xy
        else:
            k = np.ones(len(m))
            r = m - y_v
            sse = np.einsum("ij,ij->i", r, r)
        j = int(np.argmin(sse))
        return float(sse[j]), j, float(k[j]), float(d)

    coarse = np.arange(0.0, max_delay_s + grid_s / 2, 4 * grid_s)
    best = min((at(d) for d in coarse), key=lambda b: b[0])
    fine = np.arange(max(0.0, best[3] - 4 * grid_s),
                     min(max_delay_s, best[3] + 4 * grid_s) + grid_s / 2, grid_s)
    return min([best] + [at(d) for d in fine], key=lambda b: b[0])


def _fit_setup(sp_t, sp_v, y_t, y_v, max_delay_s: float, grid_s: float):
    sp_t, sp_v = np.asarray(sp_t, float), np.asarray(sp_v, float)
    y_t, y_v = np.asarray(y_t, float), np.asarray(y_v, float)
    keep = (y_t >= sp_t[0] + max_delay_s) & (y_t <= sp_t[-1])
    y_t, y_v = y_t[keep], y_v[keep]
    if len(y_t) < 10:
        raise ValueError("fewer than 10 measurements inside the setpoints")
    n_grid = int(math.ceil((sp_t[-1] - sp_t[0]) / grid_s)) + 2
    grid = sp_t[0] + grid_s * np.arange(n_grid)
    idx = np.clip(np.searchsorted(sp_t, grid, side="right") - 1, 0, len(sp_v) - 1)
    return sp_v[idx], float(sp_t[0]), y_t, y_v


def _r2(sse: float, y_v: np.ndarray) -> float:
    ss = float(np.sum((y_v - y_v.mean()) ** 2))
    return 1.0 - sse / ss if ss > 0 else math.nan


@dataclass(frozen=True)
class LagFit:
    """Measured rate ~ gain * lag(setpoint(t - delay)), ``tau`` the lag's time constant;
    ``r2`` = 1 - SSE / SS(y)."""

    delay_s: float
    tau_s: float
    gain: float
    r2: float
    n: int

    @property
    def lag_s(self) -> float:
        """delay + tau: where the fitted step response reaches 63 %."""
        return self.delay_s + self.tau_s

    @property
    def rise_s(self) -> float:
        """10-90 % rise time of the fitted response: tau ln 9."""
        return self.tau_s * math.log(9.0)


def fit_delay_lag(sp_t: np.ndarray, sp_v: np.ndarray, y_t: np.ndarray, y_v: np.ndarray,
                  free_gain: bool = False, max_delay_s: float = 0.2,
                  taus_s: np.ndarray | None = None, grid_s: float = 5e-4) -> LagFit:
    """Least-squares fit of a pure delay and a first-order lag from the setpoint (held
    from each ``sp_t`` to the next) to the measurement ``y`` sampled at ``y_t``; gain 1
    (a rate loop with an integrator) unless ``free_gain``. Delays on a ``grid_s`` grid
    up to ``max_delay_s``; taus 1..200 ms (0.5 ms steps to 60 ms) by default."""
    if taus_s is None:
        taus_s = np.concatenate([np.arange(1, 60, 0.5), np.arange(60, 201, 2.0)]) * 1e-3
    u, t0, y_t, y_v = _fit_setup(sp_t, sp_v, y_t, y_v, max_delay_s, grid_s)
    x = first_order_grid(u, grid_s, taus_s)
    sse, j, k, d = _best_delay(x, t0, grid_s, y_t, y_v, max_delay_s, free_gain)
    return LagFit(d, float(taus_s[j]), k, _r2(sse, y_v), len(y_t))


@dataclass(frozen=True)
class SecondOrderFit:
    """Measured rate ~ wn^2 / (s^2 + 2 zeta wn s + wn^2) e^(-s delay) setpoint, with the
    10-90 % rise time (s) and overshoot (fraction) of that model's step response."""

    delay_s: float
    wn_rad_s: float
    zeta: float
    r2: float
    rise_s: float
    overshoot: float


def step_of_second_order(wn_rad_s: float, zeta: float, dt_s: float = 1e-4) -> tuple[float,
                                                                                      float]:
    """(10-90 % rise time s, overshoot fraction) of wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    n = int(15.0 / (min(zeta, 1.0) * wn_rad_s) / dt_s) + 2
    u = np.ones(n)
    u[0] = 0.0
    y = second_order_grid(u, dt_s, np.array([wn_rad_s]), np.array([zeta]))[0]
    t = dt_s * np.arange(n)
    return _crossing(t, y, 0.9) - _crossing(t, y, 0.1), max(0.0, float(y.max()) - 1.0)


def fit_delay_second_order(sp_t: np.ndarray, sp_v: np.ndarray, y_t: np.ndarray,
                           y_v: np.ndarray, max_delay_s: float = 0.2,
                           grid_s: float = 5e-4) -> SecondOrderFit:
    """Least-squares fit of a pure delay and a unit-gain second-order lag from the held
    setpoint to ``y``: wn 8-150 rad/s and zeta 0.2-1.5 on a coarse grid, then two finer
    ones around the best (wn to 0.5 %, zeta to 0.005). Its overshoot says how well
    damped the loop is, which a first-order fit cannot."""
    u, t0, y_t, y_v = _fit_setup(sp_t, sp_v, y_t, y_v, max_delay_s, grid_s)
    wns, zs = np.meshgrid(np.geomspace(8.0, 150.0, 32), np.arange(0.2, 1.5001, 0.1))
    for stage in range(3):
        wns, zs = wns.ravel(), zs.ravel()
        sse, j, _k, d = _best_delay(second_order_grid(u, grid_s, wns, zs), t0, grid_s, y_t,
                                    y_v, max_delay_s, False)
        wn, z = float(wns[j]), float(zs[j])
        if stage == 0:
            wns, zs = np.meshgrid(wn * np.geomspace(0.9, 1.1, 11),
                                  np.clip(z + np.arange(-0.1, 0.1001, 0.02), 0.05, None))
        else:
            wns, zs = np.meshgrid(wn * np.geomspace(0.975, 1.025, 11),
                                  np.clip(z + np.arange(-0.025, 0.02501, 0.005), 0.05, None))
    rise, over = step_of_second_order(wn, z)
    return SecondOrderFit(d, wn, z, _r2(sse, y_v), rise, over)


def second_order_frequency(wn_rad_s: float, zeta: float, delay_s: float,
                           f_hz: float) -> tuple[float, float]:
    """(gain, phase lag as a time in s) of wn^2 / (s^2 + 2 zeta wn s + wn^2) e^(-s delay)
    at ``f_hz``: what an outer loop crossing over there sees of the rate loop."""
    w = 2.0 * math.pi * f_hz
    h = wn_rad_s ** 2 / complex(wn_rad_s ** 2 - w * w, 2.0 * zeta * wn_rad_s * w)
    phase = -math.atan2(h.imag, h.real) + w * delay_s  # lag, rad (>= 0)
    return abs(h), phase / w


def second_order_peak_db(zeta: float) -> float:
    """Resonance peak (dB) of the unit-gain second-order lag (0 for zeta >= 1/sqrt 2)."""
    if zeta >= 1.0 / math.sqrt(2.0):
        return 0.0
    return -20.0 * math.log10(2.0 * zeta * math.sqrt(1.0 - zeta * zeta))


@dataclass(frozen=True)
class StepMetrics:
    """A normalized step response (0 before, 1 at the target): times after the step (s)
    at which it crosses 10 / 50 / 90 %, the 10-90 % rise time, the overshoot past 1,
    and the largest deviation from 1 in the window's last third (settled?)."""

    t10_s: float
    t50_s: float
    t90_s: float
    rise_s: float
    overshoot: float
    late_error: float


def _crossing(t: np.ndarray, f: np.ndarray, level: float) -> float:
    above = np.nonzero(f >= level)[0]
    if len(above) == 0:
        return math.nan
    i = int(above[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - f[i - 1]) / (f[i] - f[i - 1]) * (t[i] - t[i - 1]))


def normalized_step(t: np.ndarray, y: np.ndarray, t_step: float, y_from: float,
                    y_to: float, window_s: float, dt_s: float = 1e-3) -> np.ndarray:
    """``(y - y_from) / (y_to - y_from)`` interpolated on ``dt_s`` steps over
    ``[t_step, t_step + window_s]``."""
    tg = t_step + dt_s * np.arange(int(round(window_s / dt_s)) + 1)
    return (np.interp(tg, t, y) - y_from) / (y_to - y_from)


def step_metrics(f: np.ndarray, dt_s: float = 1e-3, smooth_s: float = 0.016) -> StepMetrics:
    """:class:`StepMetrics` of a normalized response sampled every ``dt_s`` from the
    step on; the peak and the late error are read after a centred moving mean over
    ``smooth_s`` (sensor noise: SIH's gyro has 0.14 / 0.07 rad/s of it on roll / pitch
    when armed, ``sih.cpp``), the crossings on the raw curve."""
    f = np.asarray(f, float)
    if len(f) < 3:
        return StepMetrics(*(math.nan,) * 6)
    t = dt_s * np.arange(len(f))
    t10, t50, t90 = (_crossing(t, f, lv) for lv in (0.1, 0.5, 0.9))
    w = max(1, int(round(smooth_s / dt_s)) | 1)
    fs = np.convolve(f, np.ones(w) / w, mode="valid")
    ts = t[w // 2: w // 2 + len(fs)]
    over = max(0.0, float(np.max(fs)) - 1.0)
    late = ts >= t[-1] * 2.0 / 3.0
    late_err = float(np.max(np.abs(fs[late] - 1.0))) if np.any(late) else math.nan
    return StepMetrics(t10, t50, t90, t90 - t10, over, late_err)


def damping_from_overshoot(overshoot: float) -> float:
    """The damping ratio of a second-order system with that step overshoot (1 when 0)."""
    if not overshoot > 0:
        return 1.0
    ln = math.log(overshoot)
    return -ln / math.sqrt(math.pi ** 2 + ln * ln)


@dataclass(frozen=True)
class Doublet:
    """Rate +amplitude for ``half_s`` from ``t_s`` (s after the program start), then
    -amplitude for ``half_s``."""

    t_s: float
    amplitude_rad_s: float
    half_s: float

    def value(self, t: float) -> float | None:
        if self.t_s <= t < self.t_s + self.half_s:
            return self.amplitude_rad_s
        if self.t_s + self.half_s <= t < self.t_s + 2 * self.half_s:
            return -self.amplitude_rad_s
        return None

    @property
    def end_s(self) -> float:
        return self.t_s + 2 * self.half_s


def doublet_program(amplitude_rad_s: float, repeats: int, short_half_s: float = 0.15,
                    long_half_s: float = 0.3, long_scale: float = 0.8, rest_s: float = 1.0,
                    lead_s: float = 0.8) -> tuple[list[Doublet], float]:
    """The doublets of one axis: ``repeats`` times a short one at ``amplitude`` and a
    long one at ``long_scale`` of it (its halves settle: the step metrics), each
    followed by ``rest_s``; and the program's length (s)."""
    out, t = [], lead_s
    for _ in range(repeats):
        for amp, half in ((amplitude_rad_s, short_half_s),
                          (long_scale * amplitude_rad_s, long_half_s)):
            out.append(Doublet(t, amp, half))
            t += 2 * half + rest_s
    return out, t


def euler_from_q(q: Sequence[float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of a NED->FRD quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


# -- the vehicle ---------------------------------------------------------------------------


@dataclass
class Record:
    """What a doublet run records, each row starting with the PX4 stamp (s, its boot
    clock) and the local arrival or send time (s, host monotonic)."""

    att: list[tuple] = field(default_factory=list)  # stamp, rx, roll, pitch, yaw, p, q, r
    imu: list[tuple] = field(default_factory=list)  # stamp, rx, gyro x, y, z
    servo: list[tuple] = field(default_factory=list)  # stamp, rx, PWM 1..4
    sp: list[tuple] = field(default_factory=list)  # answered stamp, sent, p, q, r, thrust
    echo: list[tuple] = field(default_factory=list)  # newest att stamp, rx, ATTITUDE_TARGET p, q
    on: bool = False


class Px4Link:
    """One MAVLink connection to PX4 as a ground station, with the project's session."""

    def __init__(self, log: Callable[[str], None]) -> None:
        self.log = log
        self.s: VehicleSession | None = None
        self.link = None
        self.rec = Record()
        self.att: tuple[float, ...] | None = None  # roll, pitch, yaw, p, q, r
        self.pos: tuple[float, float, float, float] | None = None  # z, vx, vy, vz (NED)
        self.alt_amsl_m: float | None = None
        self.thrust_sp: float | None = None
        self.att_stamp_s = math.nan  # PX4 stamp of the newest ATTITUDE_QUATERNION
        self.driver: Callable[[float, float], None] | None = None  # called on each one
        self.shell_out: list[bytes] = []
        self.armed_by_us = False  # once set, an error lands the vehicle
        self.record_dir: Path | None = None  # --record: the raw doublet records
        self._hb: asyncio.Task | None = None

    async def open(self, url: str, bind: str | None) -> None:
        u = parse_url(url)
        if bind and u.scheme is Scheme.UDPOUT:
            host, _, port = bind.rpartition(":")
            self.link = UdpLink(url, (host, int(port)), (u.address,), system_id=255,
                                component_id=190, on_message=self._on)
            await self.link.start()
        else:
            self.link = await open_link(url, system_id=255, component_id=190,
                                        on_message=self._on)
        self.s = VehicleSession(self.link.send)
        self._hb = asyncio.get_running_loop().create_task(self._heartbeat())

    async def _heartbeat(self) -> None:
        # A ground station's HEARTBEAT (PX4 counts a GCS link by it: NAV_DLL_ACT).
        while True:
            self.s.send(self.s.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0,
                                                    MAV_STATE_ACTIVE))
            await asyncio.sleep(1.0)

    def close(self) -> None:
        if self._hb is not None:
            self._hb.cancel()
        if self.link is not None:
            self.link.close()

    def _on(self, msg, _peer) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        rec = self.rec
        if kind == "ATTITUDE_QUATERNION":
            r, p, y = euler_from_q((msg.q1, msg.q2, msg.q3, msg.q4))
            self.att = (r, p, y, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            self.att_stamp_s = msg.time_boot_ms * 1e-3
            if rec.on:
                rec.att.append((self.att_stamp_s, now, *self.att))
        elif kind == "LOCAL_POSITION_NED":
            self.pos = (msg.z, msg.vx, msg.vy, msg.vz)
        elif kind == "GLOBAL_POSITION_INT":
            self.alt_amsl_m = msg.alt * 1e-3
        elif kind == "ATTITUDE_TARGET":
            self.thrust_sp = msg.thrust
            if rec.on:
                rec.echo.append((self.att_stamp_s, now, msg.body_roll_rate, msg.body_pitch_rate))
        elif kind == "HIGHRES_IMU" and rec.on:
            rec.imu.append((msg.time_usec * 1e-6, now, msg.xgyro, msg.ygyro, msg.zgyro))
        elif kind == "SERVO_OUTPUT_RAW" and rec.on:
            rec.servo.append((msg.time_usec * 1e-6, now, msg.servo1_raw, msg.servo2_raw,
                              msg.servo3_raw, msg.servo4_raw))
        elif kind == "SERIAL_CONTROL":
            self.shell_out.append(bytes(msg.data[:msg.count]))
        self.s.handle(msg, now)
        if kind == "ATTITUDE_QUATERNION" and self.driver is not None:
            self.driver(self.att_stamp_s, now)

    # -- helpers -----------------------------------------------------------------------

    async def params(self, names: Sequence[str]) -> dict[str, float]:
        out = {}
        for n in names:
            try:
                out[n] = await self.s.read_param(n)
            except TimeoutError:
                out[n] = math.nan
        return out

    async def shell(self, command: str, wait_s: float = 1.5) -> str:
        """Run one PX4 shell command over MAVLink (SERIAL_CONTROL to the shell device,
        ``mavlink_shell.cpp``) and return what it printed (empty when nothing came)."""
        s = self.s
        self.shell_out.clear()
        flags = SERIAL_SHELL_FLAGS
        data = (command + "\n").encode()
        for i in range(0, len(data), 70):
            chunk = list(data[i:i + 70])
            s.send(s.mav.serial_control_encode(SERIAL_CONTROL_DEV_SHELL, flags, 0, 0,
                                               len(chunk), chunk + [0] * (70 - len(chunk))))
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            await asyncio.sleep(0.1)  # poll: the shell answers what it has
            s.send(s.mav.serial_control_encode(SERIAL_CONTROL_DEV_SHELL, flags, 0, 0, 0,
                                               [0] * 70))
            if b"pxh> " in b"".join(self.shell_out)[len(command):]:
                break
        return b"".join(self.shell_out).decode(errors="replace")

    async def wait_ready(self, timeout_s: float) -> None:
        s = self.s
        deadline = time.monotonic() + timeout_s
        asked = False
        while waits := estimator_waits(s.status, s.intake.position_age_s(time.monotonic())):
            if time.monotonic() > deadline:
                texts = texts_since(s.status_texts, deadline - timeout_s)
                raise AutotuneError("PX4 not ready for take-off after "
                                    f"{timeout_s:.0f} s: " + "; ".join(waits + texts))
            if not asked and time.monotonic() > deadline - timeout_s + 5.0:
                with contextlib.suppress(CommandError):
                    await s.request_prearm_report()  # PX4 says why, as STATUSTEXT
                asked = True
            await asyncio.sleep(0.5)

    async def set_streams(self, rates: dict[int, float]) -> None:
        for msg_id, hz in rates.items():
            try:
                await self.s.set_message_interval(msg_id, hz)
            except CommandError as exc:
                self.log(f"  (message {msg_id} at {hz:g} Hz refused: {exc})")

    async def wait_until(self, pred: Callable[[], bool], timeout_s: float, what: str,
                         abort: Callable[[], str | None] | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if abort is not None and (why := abort()):
                raise AutotuneError(f"{what}: {why}")
            if time.monotonic() > deadline:
                raise AutotuneError(f"{what}: not within {timeout_s:.0f} s")
            await asyncio.sleep(0.1)

    def mode_name(self) -> str:
        m = self.s.status.mode
        return m.value if m is not None else f"custom_mode {self.s.status.custom_mode:#x}"

    # -- flight ------------------------------------------------------------------------

    async def takeoff(self, height_m: float) -> None:
        s = self.s
        await self.wait_until(lambda: self.alt_amsl_m is not None, 5.0,
                              "GLOBAL_POSITION_INT (altitude for the take-off)")
        if s.status.mode is not Mode.HOLD:
            # PX4 runs its pre-flight checks for the mode it is in: disarmed in OFFBOARD
            # without setpoints (or in a mode that needs RC) it reports UNINIT for ever.
            self.log(f"switching from {self.mode_name()} to HOLD before the take-off")
            with contextlib.suppress(CommandError):
                await s.set_mode(Mode.HOLD)
        await self.wait_ready(120.0)
        z0 = self.pos[0]
        target = self.alt_amsl_m + height_m
        self.log(f"take-off to {height_m:.1f} m (PX4 MAV_CMD_NAV_TAKEOFF, {target:.1f} m AMSL)")
        nan = math.nan
        await s.command(MAV_CMD_NAV_TAKEOFF, (nan, 0.0, 0.0, nan, nan, nan, target))
        self.armed_by_us = True
        await s.arm(True)
        await self.wait_until(lambda: s.status.armed, 3.0, "HEARTBEAT armed after the ACK")

        def abort() -> str | None:
            return None if s.status.armed else "disarmed (" + "; ".join(
                texts_since(s.status_texts, time.monotonic() - 10.0)) + ")"

        await self.wait_until(lambda: s.status.mode is Mode.HOLD and z0 - self.pos[0]
                              > height_m - 0.3, 60.0, "take-off (AUTO.LOITER at height)", abort)
        self.log(f"  holding at {z0 - self.pos[0]:.2f} m in {self.mode_name()}")

    async def land(self, timeout_s: float = 90.0) -> None:
        s = self.s
        self.log("land (PX4 LAND), waiting for the disarm")
        await s.set_mode(Mode.LAND)
        await self.wait_until(lambda: not s.status.armed, timeout_s, "landing and disarm")
        self.armed_by_us = False
        self.log("  disarmed")

    # -- autotune ----------------------------------------------------------------------

    async def ensure_module(self, start: bool) -> str:
        """'running', 'started' or 'unknown' (no shell answer)."""
        out = await self.shell("mc_autotune_attitude_control status")
        if not out:
            return "unknown"
        if "not running" not in out:
            return "running"
        if not start:
            raise AutotuneError("mc_autotune_attitude_control is not running (PX4 starts it "
                                "at boot only with MC_AT_EN 1; --start-module starts it now)")
        out = await self.shell("mc_autotune_attitude_control start")
        check = await self.shell("mc_autotune_attitude_control status")
        if "not running" in check or not check:
            raise AutotuneError(f"could not start mc_autotune_attitude_control: {out.strip()!r}")
        return "started"

    async def autotune_status(self) -> dict:
        """The module's last uORB status (``listener``): numbers and arrays; {} if none."""
        out = await self.shell("listener autotune_attitude_control_status", 1.0)
        return parse_listener(out)

    async def poll_autotune(self, confirmation: int) -> tuple[int, int]:
        s = self.s
        sys_id, comp_id = s.target
        s.send(s.mav.command_long_encode(sys_id, comp_id, MAV_CMD_DO_AUTOTUNE_ENABLE,
                                         confirmation & 0xFF, 1.0, 0, 0, 0, 0, 0, 0))
        ack = await s.wait_for(lambda m: m.get_type() == "COMMAND_ACK"
                               and m.command == MAV_CMD_DO_AUTOTUNE_ENABLE, 1.0)
        return ack.result, ack.progress

    async def run_autotune(self, timeout_s: float, detail: bool) -> list[dict]:
        """From MAV_CMD_DO_AUTOTUNE_ENABLE to the module's WAIT_FOR_DISARM; the phases
        seen, each with when it began (s). With ``detail`` the module's own state is read
        too (``listener``, MAVLink shell) and, in each axis's 2 s pause (its model frozen),
        the standard-form gains it identified for that axis."""
        s = self.s
        t0 = time.monotonic()
        phases: list[dict] = []
        identified: dict[str, dict] = {}
        seen_progress, n, misses, last = 0, 0, 0, None
        self.log("autotune: MAV_CMD_DO_AUTOTUNE_ENABLE, re-sent every second (as QGC does)")
        while True:
            tick = time.monotonic()
            elapsed = tick - t0
            if elapsed > timeout_s:
                raise AutotuneError(f"autotune not done within {timeout_s:.0f} s (last: "
                                    f"{last}); PX4's module gives up an axis after 20 s")
            if not s.status.armed or s.status.mode is not Mode.HOLD:
                raise AutotuneError(f"autotune interrupted: {self.mode_name()}, armed "
                                    f"{s.status.armed}; " + "; ".join(
                                        texts_since(s.status_texts, t0)))
            try:
                result, progress = await self.poll_autotune(n)
                misses = 0
            except TimeoutError:
                misses += 1
                if misses >= 5:
                    raise AutotuneError("no COMMAND_ACK to MAV_CMD_DO_AUTOTUNE_ENABLE "
                                        "(5 tries)") from None
                continue
            n += 1
            phase = autotune_phase(result, progress)
            if phase == "fail" or result not in (MAV_RESULT_IN_PROGRESS, MAV_RESULT_ACCEPTED):
                why = verification_problems(identified)
                raise AutotuneError(
                    f"PX4's autotune {phase} (COMMAND_ACK result {result}) after "
                    f"{elapsed:.0f} s, in {last[1] or last[0] if last else '?'}"
                    + (f"; its verification refuses: {'; '.join(why)}" if why else
                       " (an axis not converged within 20 s, or sticks moved)"))
            if progress < seen_progress:
                # Back to idle unseen (FAIL lasts 2 s): this poll has just restarted it.
                raise AutotuneError(f"autotune went back from {seen_progress} % to "
                                    f"{progress} %: it failed between two polls")
            seen_progress = progress
            state = None
            if detail:
                st = await self.autotune_status()
                if not st:
                    detail = False  # no shell on this link: the ACKs alone from now on
                    self.log("  (no answer from PX4's shell: progress from the ACKs only)")
                state = MODULE_STATES.get(int(st.get("state", -1)))
                axis = (state or "").removesuffix("_pause")
                if state and state.endswith("_pause") and axis not in identified:
                    identified[axis] = {k: st[k] for k in ("kc", "ki", "kd", "att_p", "fitness",
                                                           "coeff", "dt_model") if k in st}
            now = (phase, state)
            if now != last:
                entry = {"phase": phase, "progress": progress, "t_s": round(elapsed, 1)}
                text = f"  {elapsed:5.1f} s  {phase} ({progress} %)"
                if state is not None:
                    entry["module_state"] = state
                    text += f", module state {state}"
                    axis = state.removesuffix("_pause")
                    if state.endswith("_pause") and axis in identified:
                        entry["identified"] = identified[axis]
                        text += ": " + ", ".join(f"{k} {v:.4g}" for k, v in
                                                 identified[axis].items() if k in IDENT_SHOWN)
                phases.append(entry)
                self.log(text)
                last = now
            if phase == "init" and elapsed > INIT_STALL_S:
                raise AutotuneError("autotune stays in init: is mc_autotune_attitude_control "
                                    "running (MC_AT_EN, --start-module)?")
            if progress >= WAIT_FOR_DISARM or result == MAV_RESULT_ACCEPTED:
                return phases
            await asyncio.sleep(max(0.0, tick + 1.0 - time.monotonic()))

    async def wait_applied(self, before: dict[str, float], timeout_s: float = 20.0) -> None:
        """After the disarm: PX4 saves the gains, 2 s later MC_AT_START goes back to 0."""
        deadline = time.monotonic() + timeout_s
        while True:
            start = await self.s.read_param("MC_AT_START")
            if start == 0:
                return
            if time.monotonic() > deadline:
                now = await self.params(("MC_ROLLRATE_P",))
                raise AutotuneError(f"MC_AT_START still {start:g} {timeout_s:.0f} s after the "
                                    f"disarm (MC_ROLLRATE_P {before['MC_ROLLRATE_P']:g} -> "
                                    f"{now['MC_ROLLRATE_P']:g}): gains not applied")
            await asyncio.sleep(0.5)

    # -- rate response -----------------------------------------------------------------

    async def measure(self, amplitude_rad_s: float, repeats: int, rate_hz: float) -> dict:
        """Doublets on roll then pitch in OFFBOARD (module doc, step 6), each axis
        analysed by :func:`analyse_axis`."""
        await self.set_streams({**MEASURE_STREAMS_HZ, 31: rate_hz})
        await asyncio.sleep(3.0)  # settle in HOLD
        thr = []
        for _ in range(40):
            if self.thrust_sp is not None:
                thr.append(self.thrust_sp)
            await asyncio.sleep(0.05)
        if not thr:
            raise AutotuneError("no ATTITUDE_TARGET: PX4's hover thrust unknown")
        hover = float(np.median(thr))
        self.log(f"measure: hover thrust {hover:.3f} (PX4's setpoint in HOLD)")
        results = {"hover_thrust": hover, "doublet_rad_s": amplitude_rad_s, "repeats": repeats,
                   "axes": {}}
        for axis, name in enumerate(("roll", "pitch")):
            program, length = doublet_program(amplitude_rad_s, repeats)
            t_prog = await self._fly_doublets(axis, program, length, hover)
            if self.record_dir is not None:
                self.record_dir.mkdir(parents=True, exist_ok=True)
                save_record(self.record_dir / f"{name}.npz", self.rec, axis, program, t_prog)
            r = results["axes"][name] = analyse_axis(self.rec, axis, program, t_prog)
            self.log(summary_line(name, r))
            await asyncio.sleep(4.0)  # HOLD brings it back
        return results

    def _doublet_setpoint(self, t: float | None, axis: int, program: list[Doublet],
                          hover: float, z_hold: float,
                          yaw_hold: float) -> tuple[tuple[float, float, float], float]:
        """Body rates (rad/s) and thrust at ``t`` s into the program (None: before it):
        the doublet on ``axis``, open loop from its start until 0.25 s after its end; a
        slow level, heading and height hold otherwise (no effect on the fit, which takes
        the setpoints as sent)."""
        roll, pitch, yaw, *_ = self.att
        z, _vx, _vy, vz = self.pos
        k_att = 3.0  # 1/s
        rates = [-k_att * roll, -k_att * pitch, -1.0 * math.remainder(yaw - yaw_hold, math.tau)]
        if t is not None:
            for d in program:
                v = d.value(t)
                if v is not None:
                    rates[axis] = v
                    break
                if d.t_s <= t < d.end_s + 0.25:
                    rates[axis] = 0.0
                    break
        lift = 1.0 + (2.0 * (z - z_hold) + 2.5 * vz) / 9.81  # NED: below / sinking -> more
        thrust = hover * lift / max(0.5, math.cos(roll) * math.cos(pitch))
        return (rates[0], rates[1], rates[2]), min(0.95, max(0.05, thrust))

    async def _fly_doublets(self, axis: int, program: list[Doublet], length: float,
                            hover: float) -> float:
        """Send one setpoint per ATTITUDE_QUATERNION, switch to OFFBOARD, fly the program
        in PX4's time (its stamps: a SITL that runs slower than the host stretches
        nothing), back to HOLD; the program's start (PX4 s). Records into ``self.rec``.
        The setpoint is computed and sent in the receive path, as the companion does."""
        s = self.s
        self.rec = Record(on=True)
        z_hold, yaw_hold = self.pos[0], self.att[2]
        start: list[float] = []  # the program's start (PX4 s), once in OFFBOARD

        def drive(stamp_s: float, now: float) -> None:
            t = stamp_s - start[0] if start else None
            rates, thrust = self._doublet_setpoint(t, axis, program, hover, z_hold, yaw_hold)
            s.send_rates_thrust(int(stamp_s * 1e3), rates, thrust)
            self.rec.sp.append((stamp_s, time.monotonic(), *rates, thrust))

        self.driver = drive
        name = ("roll", "pitch")[axis]
        try:
            await asyncio.sleep(0.5)  # PX4 takes OFFBOARD once setpoints arrive
            await s.set_mode(Mode.OFFBOARD)
            await self.wait_until(lambda: s.status.mode is Mode.OFFBOARD, 3.0,
                                  "HEARTBEAT in OFFBOARD after the ACK")
            start.append(self.att_stamp_s)
            self.log(f"  {name}: OFFBOARD, {len(program)} doublets over {length:.1f} s "
                     "(PX4 time)")
            while self.att_stamp_s - start[0] < length:
                if s.status.mode is not Mode.OFFBOARD:
                    raise AutotuneError(f"left OFFBOARD during the {name} doublets: "
                                        f"{self.mode_name()}")
                if time.monotonic() - self.rec.att[-1][1] > 0.5:
                    raise AutotuneError("ATTITUDE_QUATERNION stopped for 0.5 s in OFFBOARD")
                await asyncio.sleep(0.05)
            await s.set_mode(Mode.HOLD)
            await self.wait_until(lambda: s.status.mode is Mode.HOLD, 3.0,
                                  "HEARTBEAT in HOLD after the ACK")
        finally:
            self.driver = None
            self.rec.on = False
        return start[0]


def analyse_axis(rec: Record, axis: int, program: list[Doublet], t_prog: float) -> dict:
    """Fit and step metrics of one axis from a :class:`Record`, all in PX4's time: each
    setpoint at the stamp of the sample it answered (so the fitted delay includes the
    round trip PX4 -> companion -> PX4, reported apart), the rates at their stamps."""
    att, sp = np.array(rec.att), np.array(rec.sp)
    t_sp, v_sp = sp[:, 0], sp[:, 2 + axis]
    t_att, y_att = att[:, 0], att[:, 5 + axis]
    seg = (t_sp >= t_prog) & (t_sp <= t_prog + program[-1].end_s + 0.8)
    fit = fit_delay_lag(t_sp[seg], v_sp[seg], t_att, y_att)
    fit_k = fit_delay_lag(t_sp[seg], v_sp[seg], t_att, y_att, free_gain=True)
    out = {"fit": {"delay_ms": 1e3 * fit.delay_s, "tau_ms": 1e3 * fit.tau_s,
                   "lag_ms": 1e3 * fit.lag_s, "r2": fit.r2, "n": fit.n},
           "fit_free_gain": {"delay_ms": 1e3 * fit_k.delay_s, "tau_ms": 1e3 * fit_k.tau_s,
                             "gain": fit_k.gain, "r2": fit_k.r2}}
    if len(rec.imu) > 20:
        imu = np.array(rec.imu)
        fi = fit_delay_lag(t_sp[seg], v_sp[seg], imu[:, 0], imu[:, 2 + axis])
        out["fit_highres_imu"] = {"delay_ms": 1e3 * fi.delay_s, "tau_ms": 1e3 * fi.tau_s,
                                  "lag_ms": 1e3 * fi.lag_s, "r2": fi.r2}
    out["round_trip_ms"] = 1e3 * setpoint_round_trip(sp, np.array(rec.echo))
    fit2 = fit_delay_second_order(t_sp[seg], v_sp[seg], t_att, y_att)
    out["fit_second_order"] = {"delay_ms": 1e3 * fit2.delay_s, "wn_rad_s": fit2.wn_rad_s,
                               "zeta": fit2.zeta, "r2": fit2.r2, "rise_ms": 1e3 * fit2.rise_s,
                               "overshoot": fit2.overshoot,
                               "peak_db": second_order_peak_db(fit2.zeta),
                               "at_hz": {}}
    for f_hz in (1, 2, 4):
        g, lag = second_order_frequency(fit2.wn_rad_s, fit2.zeta, fit2.delay_s, f_hz)
        out["fit_second_order"]["at_hz"][str(f_hz)] = {"gain": g, "lag_ms": 1e3 * lag}
    # The long doublets' halves (0 -> A, A -> -A), normalized and averaged: the noise of
    # one curve is too large for a peak.
    curves = []
    for d in program:
        if d.half_s >= LONG_HALF_MIN_S:
            t_on = t_prog + d.t_s
            before = v_sp[(t_sp < t_on) & (t_sp > t_on - 0.05)]
            y0 = float(before[-1]) if len(before) else 0.0
            curves.append(normalized_step(t_att, y_att, t_on, y0, d.amplitude_rad_s, d.half_s))
            curves.append(normalized_step(t_att, y_att, t_on + d.half_s, d.amplitude_rad_s,
                                          -d.amplitude_rad_s, d.half_s))
    if curves:
        mean = step_metrics(np.mean(curves, axis=0))
        out["steps"] = {"n": len(curves), "t10_ms": 1e3 * mean.t10_s, "t50_ms": 1e3 * mean.t50_s,
                        "t90_ms": 1e3 * mean.t90_s, "rise_ms": 1e3 * mean.rise_s,
                        "overshoot": mean.overshoot,
                        "damping_ratio": damping_from_overshoot(mean.overshoot),
                        "late_error": mean.late_error,
                        "overshoot_each": [step_metrics(c).overshoot for c in curves]}
    peaks = []  # short doublets: the fraction of the step reached in its 0.15 s (+0.1 s)
    for d in program:
        if d.half_s < LONG_HALF_MIN_S:
            sel = (t_att >= t_prog + d.t_s) & (t_att <= t_prog + d.t_s + d.half_s + 0.1)
            if np.any(sel):
                peaks.append(float(np.max(y_att[sel])) / d.amplitude_rad_s)
    out["short_doublet_peak"] = float(np.mean(peaks)) if peaks else math.nan
    quiet = np.zeros(len(t_att), bool)
    for a, b in zip(program, program[1:], strict=False):
        quiet |= (t_att > t_prog + a.end_s + 0.5) & (t_att < t_prog + b.t_s)
    out["quiet_rate_rms_rad_s"] = float(np.sqrt(np.mean(y_att[quiet] ** 2))) if np.any(quiet) \
        else math.nan
    out["saturation"] = saturation(np.array(rec.servo), t_prog, t_prog + program[-1].end_s)
    n = np.sum(seg)
    out["setpoint_rate_hz"] = float((n - 1) / (t_sp[seg][-1] - t_sp[seg][0])) if n > 1 else 0.0
    sel = (t_att >= t_prog) & (t_att <= t_prog + program[-1].end_s)
    span_host = att[sel, 1][-1] - att[sel, 1][0]
    out["px4_time_per_host_s"] = float((t_att[sel][-1] - t_att[sel][0]) / span_host)
    return out


def summary_line(name: str, r: dict) -> str:
    f, f2, st, sat = r["fit"], r["fit_second_order"], r.get("steps", {}), r["saturation"]
    return (f"  {name}: delay {f['delay_ms']:.1f} ms + lag {f['tau_ms']:.1f} ms (R^2 "
            f"{f['r2']:.3f}); 2nd order: delay {f2['delay_ms']:.1f} ms, wn "
            f"{f2['wn_rad_s']:.0f} rad/s, zeta {f2['zeta']:.2f} (R^2 {f2['r2']:.3f}); "
            f"steps: rise 10-90 % {st.get('rise_ms', math.nan):.0f} ms, overshoot "
            f"{100 * st.get('overshoot', math.nan):.0f} %; motors at a limit "
            f"{100 * sat['fraction']:.1f} % of samples")


def save_record(path: Path, rec: Record, axis: int, program: list[Doublet],
                t_prog: float) -> None:
    """One axis's raw record, for ``--analyse``."""
    np.savez(path, axis=axis, t_prog=t_prog,
             program=np.array([(d.t_s, d.amplitude_rad_s, d.half_s) for d in program]),
             **{k: np.array(getattr(rec, k)) for k in ("att", "imu", "servo", "sp", "echo")})


def load_record(path: Path) -> tuple[Record, int, list[Doublet], float]:
    d = np.load(path)
    rec = Record(**{k: [tuple(r) for r in d[k]] for k in ("att", "imu", "servo", "sp", "echo")})
    program = [Doublet(*map(float, r)) for r in d["program"]]
    return rec, int(d["axis"]), program, float(d["t_prog"])


def setpoint_round_trip(sp: np.ndarray, echo: np.ndarray) -> float:
    """Median PX4 time (s) from the sample a setpoint answered to the newest sample the
    host had received when PX4's echo of it (ATTITUDE_TARGET body rates) arrived: an
    upper bound of the PX4 time the setpoint took to get there, in 4 ms steps; nan
    without echoes. Setpoints are matched by their float32 roll and pitch rates."""
    if len(sp) == 0 or len(echo) == 0:
        return math.nan
    key = {(np.float32(r[2]).item(), np.float32(r[3]).item()): r[0] for r in sp}
    rt = [e[0] - key[(np.float32(e[2]).item(), np.float32(e[3]).item())] for e in echo
          if (np.float32(e[2]).item(), np.float32(e[3]).item()) in key]
    return float(np.median(rt)) if rt else math.nan


def saturation(servo: np.ndarray, t0: float, t1: float) -> dict:
    """How often a motor output sat at PWM_MIN or PWM_MAX in [t0, t1] (PX4 s)."""
    if len(servo) == 0:
        return {"fraction": math.nan}
    sel = (servo[:, 0] >= t0) & (servo[:, 0] <= t1)
    pwm = servo[sel, 2:6]
    if len(pwm) == 0:
        return {"fraction": math.nan}
    hi = np.any(pwm >= PWM_MAX_US - PWM_SAT_MARGIN_US, axis=1)
    lo = np.any(pwm <= PWM_MIN_US + PWM_SAT_MARGIN_US, axis=1)
    return {"fraction": float(np.mean(hi | lo)), "upper_fraction": float(np.mean(hi)),
            "lower_fraction": float(np.mean(lo)), "pwm_min": int(pwm.min()),
            "pwm_max": int(pwm.max())}


# -- the run -------------------------------------------------------------------------------


def default_url(instance: int) -> tuple[str, str]:
    """PX4 SITL instance N's GCS link and the fixed local port the tool binds."""
    return f"udpout://127.0.0.1:{18570 + instance}", f"127.0.0.1:{14560 + instance}"


def _parse_sets(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for it in items:
        name, sep, value = it.partition("=")
        if not sep:
            raise SystemExit(f"--set {it!r}: expected NAME=VALUE")
        out[name.strip().upper()] = float(value)
    return out


async def run(args, log=print) -> dict:
    url, bind = default_url(args.instance)
    if args.connect:
        url, bind = args.connect, args.bind
    px = Px4Link(log)
    px.record_dir = Path(args.record) if args.record else None
    await px.open(url, bind)
    s = px.s
    result: dict = {"connect": url, "bind": bind}
    airborne = False
    try:
        st = await s.wait_heartbeat(args.startup_timeout_s)
        if st.flavor is not Flavor.PX4:
            raise AutotuneError("this tool runs PX4's mc_autotune_attitude_control")
        log(f"PX4 system {st.system_id} on {url} (local {bind or 'any'})")
        await px.set_streams(STREAMS_HZ)
        before = await px.params(GAIN_PARAMS)
        result["gains_before"] = before
        at = await px.params(AUTOTUNE_PARAMS)
        log("gains now: " + ", ".join(f"{k} {v:.4g}" for k, v in before.items()
                                      if not k.endswith("_FF")))
        for name, value in _parse_sets(args.set).items():
            got = await s.write_param(name, value, False)
            log(f"set {name} {got:g}")
            result.setdefault("params_set", {})[name] = got
        if not args.measure_only:
            result["module"] = await px.ensure_module(args.start_module)
            log(f"mc_autotune_attitude_control: {result['module']} (MC_AT_EN {at['MC_AT_EN']:g})")
            if at["MC_AT_START"] != 0:
                raise AutotuneError("MC_AT_START is already 1: an autotune is under way or "
                                    "was left armed; reset it first")
            await s.write_param("MC_AT_APPLY", 1, True)
            await s.write_param("MC_AT_RISE_TIME", args.rise_time_s, False)
            if args.sysid_amp is not None:
                await s.write_param("MC_AT_SYSID_AMP", args.sysid_amp, False)
            result["autotune"] = {"rise_time_s": args.rise_time_s, "apply": 1,
                                  "sysid_amp": await s.read_param("MC_AT_SYSID_AMP")}
            await px.takeoff(args.height_m)
            airborne = True
            await asyncio.sleep(2.0)
            t_start = time.monotonic()
            phases = await px.run_autotune(args.timeout_s, args.detail)
            result["autotune"]["phases"] = phases
            result["autotune"]["duration_s"] = round(time.monotonic() - t_start, 1)
            await px.land()
            airborne = False
            await px.wait_applied(before)
            after = await px.params(GAIN_PARAMS)
            result["gains"] = after
            result["standard_form"] = standard_form(after)
            log("PX4 applied (after disarm):")
            for axis in AXES:
                a = axis.lower()
                sf = result["standard_form"][a]
                log(f"  {a:5s}: P {after[f'MC_{axis}RATE_P']:.4f} I {after[f'MC_{axis}RATE_I']:.4f}"
                    f" D {after[f'MC_{axis}RATE_D']:.5f} K {after[f'MC_{axis}RATE_K']:.3g}"
                    f"  att P {after[f'MC_{axis}_P']:.3f}   (kc {sf['kc']:.4f}, ki "
                    f"{sf['ki']:.3f} 1/s, kd {1e3 * sf['kd']:.2f} ms)")
        else:
            result["gains"] = await px.params(GAIN_PARAMS)
        if args.measure or args.measure_only:
            await asyncio.sleep(2.0)
            await px.takeoff(args.height_m)
            airborne = True
            result["response"] = await px.measure(args.doublet_rad_s, args.repeats,
                                                  args.rate_hz)
            result["response"]["gains"] = await px.params(GAIN_PARAMS)
            await px.land()
            airborne = False
        return result
    except BaseException:
        if airborne or s.status.armed or px.armed_by_us:
            log("error in flight: landing with PX4's LAND")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(px.land()), 120.0)
        raise
    finally:
        px.close()


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instance", type=int, default=0,
                    help="PX4 SITL instance N: udpout://127.0.0.1:18570+N from 127.0.0.1:14560+N")
    ap.add_argument("--connect", help="connection URL instead (udpin://, udpout://, tcp://, serial://)")
    ap.add_argument("--bind", help="local HOST:PORT for a udpout URL (one fixed port per PX4 boot)")
    ap.add_argument("--rise-time-s", type=float, default=0.14,
                    help="MC_AT_RISE_TIME: desired rate closed-loop rise time (0.01-0.5 s)")
    ap.add_argument("--sysid-amp", type=float, help="MC_AT_SYSID_AMP (0.1-6, PX4 default 0.7)")
    ap.add_argument("--height-m", type=float, default=5.0, help="take-off height above home")
    ap.add_argument("--timeout-s", type=float, default=150.0, help="bound on the tune itself")
    ap.add_argument("--startup-timeout-s", type=float, default=60.0)
    ap.add_argument("--start-module", action=argparse.BooleanOptionalAction, default=True,
                    help="start mc_autotune_attitude_control over the MAVLink shell if needed")
    ap.add_argument("--detail", action=argparse.BooleanOptionalAction, default=True,
                    help="read the module's status (kc, ki, kd) at each axis change (shell)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="set a float parameter before flying (e.g. gains to measure)")
    ap.add_argument("--measure", action="store_true",
                    help="after the tune, fly rate doublets in OFFBOARD and fit the response")
    ap.add_argument("--measure-only", action="store_true", help="no tune: measure the gains now")
    ap.add_argument("--doublet-rad-s", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3, help="doublet pairs per axis")
    ap.add_argument("--rate-hz", type=float, default=250.0,
                    help="ATTITUDE_QUATERNION rate asked for in OFFBOARD: one setpoint each")
    ap.add_argument("--record", metavar="DIR",
                    help="save the raw doublet records (roll.npz, pitch.npz: analyse_axis)")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--toml", metavar="OUT", help="the gains as a [px4_params] TOML snippet")
    ap.add_argument("--analyse", metavar="DIR",
                    help="no flight: analyse the records that --record saved in DIR")
    args = ap.parse_args(argv)
    if args.analyse:
        out = {}
        for f in sorted(Path(args.analyse).glob("*.npz")):
            rec, axis, program, t_prog = load_record(f)
            out[f.stem] = analyse_axis(rec, axis, program, t_prog)
            print(summary_line(f.stem, out[f.stem]))
        text = json.dumps(_json_safe(out), indent=2)
        if args.json:
            Path(args.json).write_text(text + "\n")
        return 0
    if not 0.01 <= args.rise_time_s <= 0.5:
        ap.error("--rise-time-s: MC_AT_RISE_TIME is 0.01..0.5 s")
    try:
        result = asyncio.run(run(args))
    except (AutotuneError, CommandError, TimeoutError, OSError) as exc:
        print(f"px4_autotune: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("px4_autotune: interrupted", file=sys.stderr)
        return 130
    text = json.dumps(_json_safe(result), indent=2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    what = ("PX4 mc_autotune_attitude_control, MC_AT_RISE_TIME "
            f"{args.rise_time_s:g} s" if not args.measure_only else "PX4 gains as flown")
    toml = gains_toml(result["gains"], [what, f"on {result['connect']}, "
                                        f"{time.strftime('%Y-%m-%d %H:%M')}"])
    print(toml, end="")
    if args.toml:
        Path(args.toml).parent.mkdir(parents=True, exist_ok=True)
        Path(args.toml).write_text(toml)
    return 0


if __name__ == "__main__":
    sys.exit(main())
