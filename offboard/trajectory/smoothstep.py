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
