"""The per-tick law of a flight and its statistics: one controller update per new sample.

Each new pose/attitude sample (``VehicleSession.on_state``, called in the receive path)
triggers one controller update, capped at ``rate_hz`` by a token bucket on the samples'
own time stamps; ``dt`` comes from those stamps, clamped as PX4's position controller
clamps it. Setpoints are only ever sent from a fresh update: nothing re-sends an old one.
On the ground (PRIME, ARM) the law is "idle": zero rates, zero thrust (a level thrust ramp
while lifting off). :class:`ControlTick` is a part of
``offboard.companion.flight.FlightManager`` (its state is the flight's); :class:`LoopStats`
and the trace's columns are what a tick leaves behind.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from offboard import metrics
from offboard.companion.phases import Phase
from offboard.control.rotation import q_body_z
from offboard.types import VehicleState

LATE_WINDOW = 500
"""Ticks over which lateness is judged (2 s at 250 Hz): a pause or a busy moment (a
garbage collection, another process starting: on a loaded 2-core machine half the ticks of
0.5 s were late, and the flight flew on) makes some late ticks, a computer too slow to fly
makes nearly all of them for seconds (the plant's ArduCopter quad with two CPU hogs beside
the companion: the backlog grew from the take-off on, every tick late, and without the
guard tilt 32-156 deg until the envelope guard ended it at 3 m of error, three runs of
three)."""
LATE_FRACTION = 0.8
"""Late ticks, of the window, that end the flight: on a 2-core machine running the test
suite's two workers beside it, flights that flew on had up to 85 % of a 0.5 s window and
50-85 % of a 2 s one late (median latency 20-80 ms, PX4 flavour)."""
LATE_LIMIT_SHAPED_S = 0.010
"""How long (s) after its telemetry arrived a setpoint may be sent before the tick is
late (the kernel's arrival stamp on UDP: time spent waiting in the socket while this
process was not scheduled counts), on an autopilot that slew-limits its rate targets
(ArduPilot's ATC_ACCEL_*_MAX, on by default). Measured on the plant's ArduCopter-SITL
quad on that default shaping with a noisy estimate (0.04 m / 0.1 m/s: the marginal hover
of tests/test_offboard_flight.py), every setpoint delayed by D: D = 10 and 12.5 ms flew
(tilt RMS 7.6 / 9.6 deg), 15 ms limit-cycled (40 deg), 17.5 ms flew, 20 ms limit-cycled
until the envelope guard ended it (67 deg); at 20 ms a command low-pass of 5, 15 or
25 Hz instead of 10 limit-cycled as well (40-66 deg): no cut-off flies that delay."""
LATE_LIMIT_S = 0.030
"""The same without rate-target shaping (PX4; ArduPilot with --configure). Measured on
the plant's SIH quad (PX4 flavour, SIH's rate tune) on the 0.5 g circle, every setpoint
delayed by D: D = 20 ms flew at 0.018 / 0.017 m, 40 ms at 0.098 / 0.092 m (5 x worse,
tilt peaks 63 deg)."""
# airborne, on our setpoints
LATE_PHASES = (Phase.TAKEOFF, Phase.TRANSFER, Phase.TRACK, Phase.HOVER)


def late_limit_s(shaped: bool) -> float:
    """The sample age (s) beyond which a tick is late, for an inner loop that slew-limits
    its rate targets (``shaped``) or not."""
    return LATE_LIMIT_SHAPED_S if shaped else LATE_LIMIT_S


TRACE_COLUMNS = (
    "t_s", "autopilot_t_s", "phase",
    "ref_x_m", "ref_y_m", "ref_z_m", "ref_vx_m_s", "ref_vy_m_s", "ref_vz_m_s",
    "ref_ax_m_s2", "ref_ay_m_s2", "ref_az_m_s2",
    "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "ax_m_s2", "ay_m_s2", "az_m_s2",
    "qw", "qx", "qy", "qz",
    "d_fx_n", "d_fy_n", "d_fz_n", "rate_x_rad_s", "rate_y_rad_s", "rate_z_rad_s", "thrust",
)


@dataclass
class LoopStats:
    updates: int = 0
    skipped_rate_cap: int = 0
    latency_us: list[float] = field(default_factory=list)
    send_times_s: list[float] = field(default_factory=list)

    def summary(self, period_s: float | None = None) -> dict[str, Any]:
        """Updates, setpoint rate, end-to-end latency (datagram received -> setpoint sent)
        and, with the loop's ``period_s``, the intervals between setpoints sent (local
        clock, ms: p50, p99, max) and the late ticks: intervals above 2 periods."""
        lat = np.asarray(self.latency_us) if self.latency_us else np.zeros(1)
        st = np.asarray(self.send_times_s)
        rate = float((len(st) - 1) / (st[-1] - st[0])) if len(st) > 2 else 0.0
        out = {"updates": self.updates, "setpoint_rate_hz": rate,
               "e2e_latency_us": {"p50": float(np.percentile(lat, 50)),
                                  "p99": float(np.percentile(lat, 99))}}
        if period_s is not None:
            gaps = np.diff(st) if len(st) > 1 else np.zeros(1)
            out["tick_interval_ms"] = {"p50": float(np.percentile(gaps, 50)) * 1e3,
                                       "p99": float(np.percentile(gaps, 99)) * 1e3,
                                       "max": float(gaps.max()) * 1e3}
            out["late_ticks"] = int(np.count_nonzero(gaps > 2.0 * period_s))
        return out


class ControlTick:
    """The receive path's control update and the tracking summary (FlightManager's)."""

    def _on_state(self, state: VehicleState, rx_s: float) -> None:
        if not self._streaming:
            return
        # Rate cap as a token bucket on the samples' own time stamps (jitter-free): credit
        # accrues at rate_hz, at most 2 updates' worth, so telemetry faster than rate_hz
        # is thinned to rate_hz on average, and telemetry at rate_hz with an uneven
        # spacing (ArduPilot's 400 Hz scheduler sends 250 Hz as 2, 3, 5 ms gaps) is kept.
        period = 1.0 / self.opt.rate_hz
        t = state.vehicle_time_s  # the loop's dt and the reference run on the vehicle's clock
        last = self._last_tick_t
        if last is not None and t <= last:
            return  # not a new sample
        self._last_tick_t = t
        self._credit = min(2.0, self._credit + (period if last is None else t - last)
                           * self.opt.rate_hz)
        if self._credit < 0.999:
            self.stats.skipped_rate_cap += 1
            return
        self._credit -= 1.0
        gap = period if self._last_sample_t is None else t - self._last_sample_t
        dt = min(max(gap, 0.5 * period), 0.05)  # PX4 mc_pos_control clamps dt likewise
        self._last_sample_t = t
        # The controller flies a velocity consistent with the position (velocity_blend);
        # the trace keeps what the autopilot reported.
        flown = self._velocity.apply(state, gap)
        s = self.session
        if self.phase is Phase.ENGAGE:  # the pilot flies: a hold, in case of the switch
            hold = self._hold_setpoint(flown, dt)
            if hold is None:
                return
            (rates, thrust), ref, d_f = hold, None, None
        elif self.phase in (Phase.PRIME, Phase.ARM) or self._ref is None:
            rates, thrust, ref, d_f = (0.0, 0.0, 0.0), 0.0, None, None
            if self._liftoff_t0 is not None:  # lift-off: level, ramped thrust
                thrust = self._liftoff_thrust()
        else:
            # The reference at the sample's own time (the autopilot's stamp), not at its
            # arrival: telemetry that arrives unevenly late (ArduCopter SITL: 0-9 ms,
            # median 3 ms above the least) would otherwise read as a tracking error of
            # speed x lateness; and on the vehicle's clock, which is its physics' clock
            # (a SITL world slowed by a loaded host gets the trajectory at its own pace).
            ref = self._ref.sample(t - self._ref_t0)
            fence = self.opt.geofence
            breach = None if fence is None else fence.violation(state.position_m)
            if breach is not None:
                self._streaming = False
                self._spawn(self._failsafe(f"geofence: {breach}"))
                return
            try:
                sp = self.controller.update(flown, ref, dt)
            except Exception as exc:  # any controller fault ends streaming
                self._streaming = False
                self._spawn(self._failsafe(
                    f"controller update failed: {type(exc).__name__}: {exc}"))
                return
            rates, thrust, d_f = sp.body_rates_rad_s, sp.thrust_normalized, sp.disturbance_force_n
            if self._transfer_drag is not None and d_f is not None \
                    and self.phase in (Phase.TAKEOFF, Phase.TRANSFER):  # (PID: no d_f)
                self._transfer_drag.add(flown.velocity_m_s, d_f)
            if self._guarding and self._envelope_trip is None:
                self._envelope_trip = self._envelope.update(t, ref.position_m,
                                                            ref.velocity_m_s, flown, thrust)
            if not all(map(math.isfinite, (*rates, thrust))):  # never sent: the autopilot holds
                self._streaming = False
                self._spawn(self._failsafe(
                    f"non-finite setpoint (rates {rates}, thrust {thrust}) from state "
                    f"{state.position_m}, {state.velocity_m_s}"))
                return
        if self.inner_loop is not None and thrust > 0.0:  # undo ArduPilot's angle boost
            thrust = self.inner_loop.thrust_to_send(thrust, q_body_z(state.attitude_q)[2])
        s.send_rates_thrust(int(state.t_s * 1e3), rates, thrust)
        sent = self.clock()
        self._last_send_s = sent
        if self.phase in (Phase.CHECKS, Phase.ENGAGE):
            return  # PX4's idle stream, the pilot's hold: not part of the flight's figures
        if self.phase in LATE_PHASES and self._too_late(sent - rx_s):
            return
        st = self.stats
        st.updates += 1
        st.send_times_s.append(sent)
        st.latency_us.append((sent - rx_s) * 1e6)
        if ref is not None:
            if self.phase is Phase.TRACK:
                self._track_rows.append((ref.t_s, ref.position_m, state.position_m, rx_s))
            if self.trace is not None:
                d = d_f or (math.nan, math.nan, math.nan)
                self.trace.write((state.t_s, t, self.phase.value, *ref.position_m,
                                  *ref.velocity_m_s, *ref.acceleration_m_s2, *state.position_m,
                                  *state.velocity_m_s,
                                  *state.acceleration_m_s2, *state.attitude_q, *d, *rates, thrust))

    def _too_late(self, age_s: float) -> bool:
        """Count this tick's lateness (the time from its telemetry's arrival to the setpoint:
        what this computer added to the loop's delay); when over ``LATE_FRACTION`` of the
        last ``LATE_WINDOW`` ticks were late, stop streaming and fail safe (True)."""
        window = self._late
        late = 1 if age_s > self._late_limit_s else 0
        if len(window) == LATE_WINDOW:
            self._late_count -= window[0]
        window.append(late)
        self._late_count += late
        if len(window) < LATE_WINDOW or self._late_count <= LATE_FRACTION * LATE_WINDOW:
            return False
        self._streaming = False
        self._spawn(self._failsafe(
            f"control loop too late: {self._late_count} of the last {LATE_WINDOW} setpoints "
            f"sent over {self._late_limit_s * 1e3:.0f} ms after their telemetry arrived (this one "
            f"{age_s * 1e3:.0f} ms); the vehicle cannot be flown on them"))
        return True

    def _spawn(self, coro) -> None:
        """Run ``coro`` from the receive path, keeping a reference until it is done."""
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- summary ------------------------------------------------------------------------------

    def _unscore_since(self, t_s: float) -> None:
        """Someone else took the vehicle at a time after ``t_s`` (local clock: the last
        HEARTBEAT that still showed our mode) that is not known better: the track's rows
        received since are not scored (the autopilot's own mode flew them)."""
        rows = self._track_rows
        keep = [r for r in rows if r[3] <= t_s]
        if len(keep) < len(rows):
            self.log(f"tracking figures: the last {len(rows) - len(keep)} track samples not "
                     "scored (flown after the mode may have changed)")
            self._track_rows = keep

    def tracking_summary(self, tolerance_m: float, hold_s: float) -> dict:
        """MD, RMSE and response time over the TRACK phase (companion's estimate)."""
        if len(self._track_rows) < 2:
            return {}
        t = np.array([r[0] for r in self._track_rows])
        ref = np.array([r[1] for r in self._track_rows])
        pos = np.array([r[2] for r in self._track_rows])
        sc = metrics.tracking_score(t, ref, pos, tolerance_m, hold_s)
        return {"md_m": dict(zip("xyz", sc.md_m, strict=True)),
                "rmse_m": dict(zip("xyz", sc.rmse_m, strict=True)),
                "response_time_s": {"x": sc.response_time_s[0], "y": sc.response_time_s[1]},
                "max_error_m": float(np.max(np.linalg.norm(pos - ref, axis=1)))}
