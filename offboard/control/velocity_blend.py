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

Per axis, with ``y_p`` the measured position and ``y_v`` the measured velocity, an
observer of the velocity's bias ``beta`` (``y_p' = y_v + beta``)::

    e = y_p - p_c,      p_c' = y_v + beta_hat + 2 k e,      beta_hat' = k^2 e,

    v_hat = y_v + beta_hat,

both poles of the error dynamics at ``-k``: below the crossover ``k`` (rad/s) ``v_hat``
is the rate of change of the measured position (a bias, and a bias ramping, removed
within a few ``1/k``), above it the measured velocity, unfiltered. Position noise
reaches ``v_hat`` only through ``beta_hat``, an integral, so it falls as ``k^2 / omega``
above the crossover (a first-order blend, ``v_hat = y_v + k e``, passes ``k`` times the
position noise at every frequency: on the plant's noisy ArduPilot hover that drove
ArduPilot's rate shaping into a limit cycle). The filter's own position ``p_c`` is not
flown; the position fed back is the measured one. Forward Euler with the step ``dt``
(``k dt`` = 0.016 at 4 rad/s and 250 Hz); after a gap with ``k dt > 1`` (a telemetry
stall) it starts again from the measured position, keeping its bias estimate.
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

    __slots__ = ("k", "_p_c", "_beta")

    def __init__(self, crossover_rad_s: float) -> None:
        if crossover_rad_s < 0.0:
            raise ValueError(f"crossover_rad_s = {crossover_rad_s:g} must be >= 0")
        self.k = crossover_rad_s
        self._p_c: list[float] | None = None
        self._beta = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self._p_c = None
        self._beta = [0.0, 0.0, 0.0]

    @property
    def bias_m_s(self) -> tuple[float, float, float]:
        """The velocity's estimated bias against the position's rate (m/s, NED)."""
        b = self._beta
        return (b[0], b[1], b[2])

    def apply(self, state: VehicleState, dt_s: float) -> VehicleState:
        k = self.k
        if k == 0.0:
            return state
        p, v = state.position_m, state.velocity_m_s
        pc, beta = self._p_c, self._beta
        if pc is None or k * dt_s > 1.0:
            self._p_c = list(p)
        else:
            l1, l2 = 2.0 * k * dt_s, k * k * dt_s
            for i in range(3):
                e = p[i] - pc[i]
                pc[i] += (v[i] + beta[i]) * dt_s + l1 * e
                beta[i] += l2 * e
        return dataclasses.replace(state, velocity_m_s=(v[0] + beta[0], v[1] + beta[1],
                                                        v[2] + beta[2]))
