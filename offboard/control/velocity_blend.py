"""A velocity consistent with the position it is flown against (complementary filter).

Not in the paper, whose velocity measurement and position are one sensor's. An
autopilot's estimator outputs position and velocity as two states that its corrections
move separately, and on a manoeuvring vehicle they disagree for seconds at a time: PX4
SITL's EKF2 on a 0.5 g circle reports a velocity 0.2-0.4 m/s away from the rate of
change of its own position, with a 0.1-0.3 Hz pattern (its position minus the integral
of its velocity wandered 2.3 m in 19 s, measured from LOCAL_POSITION_NED alone);
ArduCopter SITL's EKF3 reads 0.8 % above its position's rate. The tracking law (25)
then settles where ``k_eta e_eta + k_v e_v = 0``: a velocity off by ``b`` leaves a
position error ``k_v / k_eta b`` (0.4 s x 0.25 m/s = 10 cm at the default gains).

Per axis, with ``y_p`` the measured position and ``y_v`` the measured velocity,

    v_hat = y_v + k (y_p - p_c),      p_c' = v_hat,

so ``e = y_p - p_c`` obeys ``e' = (y_p' - y_v) - k e``: below the crossover ``k`` (rad/s)
``v_hat`` is the rate of change of the measured position (a velocity bias ``b`` is
removed with time constant ``1/k``), above it the measured velocity. The filter's own
position ``p_c`` is not flown; the position fed back is the measured one. Forward Euler
with the step ``dt``, stable for ``k dt < 2`` (0.016 at 4 rad/s and 250 Hz); after a gap
with ``k dt > 1`` (a telemetry stall) it starts again from the measured position.
"""

from __future__ import annotations

import dataclasses

from offboard.types import VehicleState

DEFAULT_VELOCITY_CROSSOVER_RAD_S = 4.0
"""``offboard fly``'s crossover: above the 0.1-0.3 Hz (0.6-2 rad/s) of EKF2's
inconsistency, below the position loop (5 rad/s). On PX4 SITL's 0.5 g circle it took the
RMSE from 0.12 / 0.14 m to 0.040 / 0.044 m (one flight each, same tune)."""


class ConsistentVelocity:
    """``apply(state, dt)``: ``state`` with its velocity made consistent with its position.

    crossover_rad_s: ``k`` above (rad/s); 0 passes the state through unchanged.
    """

    __slots__ = ("k", "_p_c")

    def __init__(self, crossover_rad_s: float) -> None:
        if crossover_rad_s < 0.0:
            raise ValueError(f"crossover_rad_s = {crossover_rad_s:g} must be >= 0")
        self.k = crossover_rad_s
        self._p_c: list[float] | None = None

    def reset(self) -> None:
        self._p_c = None

    def apply(self, state: VehicleState, dt_s: float) -> VehicleState:
        if self.k == 0.0:
            return state
        p, v = state.position_m, state.velocity_m_s
        pc = self._p_c
        k = self.k
        if pc is None or k * dt_s > 1.0:
            self._p_c = list(p)
            return state
        vx = v[0] + k * (p[0] - pc[0])
        vy = v[1] + k * (p[1] - pc[1])
        vz = v[2] + k * (p[2] - pc[2])
        pc[0] += vx * dt_s
        pc[1] += vy * dt_s
        pc[2] += vz * dt_s
        return dataclasses.replace(state, velocity_m_s=(vx, vy, vz))
