"""Adaptive nonlinear extended state observer (ANESO), eqs (10), (24) and (31).

For each axis of the second-order plant (9), ``x1' = u + b x2`` with ``x2`` the lumped
uncertainty, the observer is (10):

    z1' = u + b z2 + k1 sat_s(dz_d(y - z1))
    z2' =         k2 sat_s(dz_d(y - z1))
    s'  = -Lambda_S s + Theta_S |y - z1|
    d'  = -Lambda_D d + Theta_D |y - z1|

with ``dz_d(e) = e - sat_d(e)`` (the dead-zone removes errors below ``d``: noise
suppression) and ``sat_s`` (corrections above ``s`` are clipped: peak attenuation from
outliers). Both levels follow a low-passed ``|y - z1|``, so they adapt to the noise
present. ``b`` is the input gain of the extended state: ``1/m`` in the translational
loop (24), where ``z4`` is the lumped force ``d_f`` in newtons, and ``1`` in the
rotational loop (31), where ``z6`` is the lumped angular acceleration ``d_l``.

The conventional linear ESO (the paper's "TC + ESO" comparator) is the same observer
with ``adaptive=False``: ``sat_s(dz_d(e))`` replaced by ``e``; gains are shared.

Gains from one bandwidth: ``k1 = 2 w0``, ``k2 = w0^2 / b`` put both poles of the linear
error dynamics at ``-w0`` (the A of the paper's proof, ``[-k1, 1; -k2, 0]`` after scaling
by ``b``, is Hurwitz).

Discretisation: forward Euler on sub-steps ``h <= 1 / k1`` (so ``w0 h <= 0.5``), the
input held over the step and the measurement interpolated linearly from the previous
one (a held measurement would bias ``z2`` by the state's motion when ``n > 1``). For the
linear part forward Euler maps the double pole at ``-w0`` to a double pole at ``1 - w0 h``
inside the unit circle, so the discrete observer is stable and non-oscillatory for
``w0 h < 1``; the adaptive levels are
linear first-order filters, discretised exactly (zero-order hold on ``|e|``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.types import ZERO3, Vec3


@dataclass(frozen=True, slots=True)
class ObserverGains:
    """Gains of one three-axis observer; the same values on every axis.

    Attributes:
        bandwidth_rad_s: ``w0``, the linear observer's double pole (rad/s).
        adaptive: True for ANESO (10), False for the linear ESO.
        lambda_s_per_s: ``Lambda_S``, decay rate of the saturation level (1/s).
        theta_s_per_s: ``Theta_S``, growth of the saturation level per unit ``|y - z1|``
            (1/s); ``Theta_S / Lambda_S`` is the level's steady gain on ``|e|``.
        lambda_d_per_s: ``Lambda_D`` (1/s), likewise for the dead-zone.
        theta_d_per_s: ``Theta_D`` (1/s).
        s0: initial saturation level (units of the measured state).
        d0: initial dead-zone level (units of the measured state).
    """

    bandwidth_rad_s: float
    adaptive: bool = True
    lambda_s_per_s: float = 10.0
    theta_s_per_s: float = 30.0
    lambda_d_per_s: float = 5.0
    theta_d_per_s: float = 5.0
    s0: float = 1.0
    d0: float = 0.0

    def linear(self) -> ObserverGains:
        """The conventional ESO with these gains (same ``k1``, ``k2``)."""
        return ObserverGains(self.bandwidth_rad_s, adaptive=False)


class Aneso3:
    """Three independent ANESO (or linear ESO) channels, eq (24) / (31) per axis."""

    __slots__ = (
        "gains", "b", "k1", "k2", "z1", "z2", "s", "d", "_h_cache", "_y_prev",
    )

    def __init__(self, gains: ObserverGains, input_gain: float) -> None:
        if gains.bandwidth_rad_s <= 0.0:
            raise ValueError("observer bandwidth_rad_s must be positive")
        self.gains = gains
        self.b = input_gain
        self.k1 = 2.0 * gains.bandwidth_rad_s
        self.k2 = gains.bandwidth_rad_s**2 / input_gain
        self._h_cache: tuple[float, int, float, float, float, float, float] | None = None
        self.reset(ZERO3)

    def reset(self, z1: Vec3, z2: Vec3 = ZERO3) -> None:
        """Start from a state estimate ``z1`` and uncertainty estimate ``z2``."""
        self.z1 = list(z1)
        self.z2 = list(z2)
        self._y_prev = list(z1)
        self.s = [self.gains.s0] * 3
        self.d = [self.gains.d0] * 3

    @property
    def estimate(self) -> Vec3:
        """``z2``: the lumped-uncertainty estimate (``d_f`` in N or ``d_l`` in rad/s^2)."""
        z2 = self.z2
        return (z2[0], z2[1], z2[2])

    def _step_constants(self, dt_s: float) -> tuple[float, int, float, float, float, float, float]:
        cache = self._h_cache
        if cache is not None and cache[0] == dt_s:
            return cache
        n = max(1, math.ceil(dt_s * self.k1 - 1e-9))
        h = dt_s / n
        g = self.gains
        a_s = math.exp(-g.lambda_s_per_s * h)
        a_d = math.exp(-g.lambda_d_per_s * h)
        b_s = g.theta_s_per_s / g.lambda_s_per_s * (1.0 - a_s) if g.lambda_s_per_s > 0 else (
            g.theta_s_per_s * h)
        b_d = g.theta_d_per_s / g.lambda_d_per_s * (1.0 - a_d) if g.lambda_d_per_s > 0 else (
            g.theta_d_per_s * h)
        cache = (dt_s, n, h, a_s, b_s, a_d, b_d)
        self._h_cache = cache
        return cache

    def update(self, y: Vec3, u: Vec3, dt_s: float) -> Vec3:
        """Advance by ``dt_s`` with measurement ``y`` and known dynamics ``u`` held.

        Args:
            y: measured state (m/s for velocity, rad/s for body rates).
            u: the known part of the state derivative, ``f + b u`` of (9)
                (m/s^2 or rad/s^2).
            dt_s: time since the previous update (s), > 0.

        Returns:
            The uncertainty estimate ``z2`` after the update.
        """
        _, n, h, a_s, b_s, a_d, b_d = self._step_constants(dt_s)
        if n > 1:
            return self._update_substeps(y, u, n, h, a_s, b_s, a_d, b_d)
        # One Euler step of (10) per axis, written out: n = 1 whenever w0 dt <= 0.5, as at
        # both loops' own rates (defaults: 15 rad/s at 250 Hz (24), 60 rad/s at 1 kHz (31)).
        k1, b, hk2 = self.k1, self.b, h * self.k2
        z1, z2, s, d = self.z1, self.z2, self.s, self.d
        y0, y1, y2 = y
        e0, e1, e2 = y0 - z1[0], y1 - z1[1], y2 - z1[2]
        if self.gains.adaptive:
            s0, s1, s2 = s
            d0, d1, d2 = d
            phi0, ae0 = _correction(e0, s0, d0)
            phi1, ae1 = _correction(e1, s1, d1)
            phi2, ae2 = _correction(e2, s2, d2)
            s[0], s[1], s[2] = a_s * s0 + b_s * ae0, a_s * s1 + b_s * ae1, a_s * s2 + b_s * ae2
            d[0], d[1], d[2] = a_d * d0 + b_d * ae0, a_d * d1 + b_d * ae1, a_d * d2 + b_d * ae2
        else:
            phi0, phi1, phi2 = e0, e1, e2
        w0, w1, w2 = z2
        z1[0] += h * (u[0] + b * w0 + k1 * phi0)
        z1[1] += h * (u[1] + b * w1 + k1 * phi1)
        z1[2] += h * (u[2] + b * w2 + k1 * phi2)
        w0, w1, w2 = w0 + hk2 * phi0, w1 + hk2 * phi1, w2 + hk2 * phi2
        z2[0], z2[1], z2[2] = w0, w1, w2
        y_prev = self._y_prev
        y_prev[0], y_prev[1], y_prev[2] = y0, y1, y2
        return (w0, w1, w2)

    def _update_substeps(
        self, y: Vec3, u: Vec3, n: int, h: float, a_s: float, b_s: float, a_d: float,
        b_d: float,
    ) -> Vec3:
        """``update`` over ``n > 1`` Euler sub-steps of ``h`` (after a long ``dt``)."""
        k1, k2, b = self.k1, self.k2, self.b
        z1, z2, s, d = self.z1, self.z2, self.s, self.d
        adaptive = self.gains.adaptive
        hk2 = h * k2
        y_prev = self._y_prev
        for i in range(3):
            yi, ui = y[i], u[i]
            # Sub-step j sees y interpolated to the end of that sub-step.
            y0, dy = y_prev[i], (yi - y_prev[i]) / n
            y_prev[i] = yi
            z1i, z2i, si, di = z1[i], z2[i], s[i], d[i]
            for j in range(1, n + 1):
                e = (y0 + j * dy if j < n else yi) - z1i
                if adaptive:
                    phi, ae = _correction(e, si, di)
                    si = a_s * si + b_s * ae
                    di = a_d * di + b_d * ae
                else:
                    phi = e
                z1i += h * (ui + b * z2i + k1 * phi)
                z2i += hk2 * phi
            z1[i], z2[i], s[i], d[i] = z1i, z2i, si, di
        return (z2[0], z2[1], z2[2])


def _correction(e: float, s: float, d: float) -> tuple[float, float]:
    """ANESO's correction ``sat_s(dz_d(e))`` of (10) for an error ``e = y - z1`` at the
    saturation level ``s`` and dead-zone level ``d``; returned with ``|e|``."""
    ae = e if e >= 0.0 else -e
    phi = ae - d  # dz_d: the part of |e| beyond the dead-zone
    if phi <= 0.0:
        phi = 0.0
    elif phi > s:  # sat_s
        phi = s
    return (-phi if e < 0.0 else phi), ae
