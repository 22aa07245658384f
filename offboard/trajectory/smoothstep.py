"""The order-7 smoothstep, used to ramp speeds with continuous jerk and snap.

``s(u) = 35 u^4 - 84 u^5 + 70 u^6 - 20 u^7`` rises from s(0) = 0 to s(1) = 1 with its
first three derivatives zero at both ends. A speed ``v = V s(t / T)`` therefore has
continuous ``v'``, ``v''`` and ``v'''``: the position it drives is C4, so acceleration,
jerk and snap are continuous where the ramp meets rest and cruise.

With ``g = u (1 - u)`` the derivatives factor neatly:
``s' = 140 g^3``, ``s'' = 420 g^2 (1 - 2u)``, ``s''' = 840 g (1 - 5 g)``,
and the integral from 0 is ``S(u) = 7 u^5 - 14 u^6 + 10 u^7 - 2.5 u^8`` with S(1) = 1/2.
"""

from __future__ import annotations


def smoothstep7(u: float) -> tuple[float, float, float, float, float]:
    """``(S, s, s', s'', s''')`` at ``u`` in [0, 1]: integral, value, 3 derivatives in u."""
    g = u * (1.0 - u)
    u4 = u * u * u * u
    value = u4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    integral = u4 * u * (7.0 + u * (-14.0 + u * (10.0 - 2.5 * u)))
    return (
        integral,
        value,
        140.0 * g * g * g,
        420.0 * g * g * (1.0 - 2.0 * u),
        840.0 * g * (1.0 - 5.0 * g),
    )


class RampProfile:
    """A coordinate (arc length, phase) and its 4 derivatives over: rest ``settle_s``,
    smoothstep ramp to ``rate`` over ``ramp_s``, cruise ``cruise_s``, ramp down, rest.
    Shared by Circle (arc length at speed ``rate``) and the shapes (phase at ``rate``)."""

    def __init__(self, rate: float, ramp_s: float, cruise_s: float, settle_s: float) -> None:
        self.rate = rate
        self.ramp_s = ramp_s
        self.t_up = settle_s
        self.t_cruise = settle_s + ramp_s
        self.t_down = self.t_cruise + cruise_s
        self.t_rest = self.t_down + ramp_s
        self.duration_s = self.t_rest + settle_s
        self.theta_ramp = 0.5 * rate * ramp_s
        self.theta_cruise_end = self.theta_ramp + rate * cruise_s
        self.theta_total = 2.0 * self.theta_ramp + rate * cruise_s

    def __call__(self, tau_s: float) -> tuple[float, float, float, float, float]:
        W, T = self.rate, self.ramp_s
        if tau_s < self.t_up:
            return 0.0, 0.0, 0.0, 0.0, 0.0
        if tau_s < self.t_cruise:
            S, s, s1, s2, s3 = smoothstep7((tau_s - self.t_up) / T)
            return W * T * S, W * s, W * s1 / T, W * s2 / (T * T), W * s3 / (T * T * T)
        if tau_s < self.t_down:
            return self.theta_ramp + W * (tau_s - self.t_cruise), W, 0.0, 0.0, 0.0
        if tau_s < self.t_rest:
            u = (tau_s - self.t_down) / T
            S, s, s1, s2, s3 = smoothstep7(u)
            theta = self.theta_cruise_end + W * T * (u - S)
            return theta, W * (1.0 - s), -W * s1 / T, -W * s2 / (T * T), -W * s3 / (T * T * T)
        return self.theta_total, 0.0, 0.0, 0.0, 0.0
