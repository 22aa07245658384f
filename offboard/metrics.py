"""Tracking and estimation figures of Table I and Figs. 4-5, from recorded time series.

All functions take numpy arrays sampled in time (``t`` in s, shape ``(N,)``; vectors
shape ``(N, 3)``, NED) and return plain floats, so the same code scores the in-process
evaluation and a flight log.

- MD, maximum deviation: ``max_t |e_i(t)|`` per axis (m).
- RMSE: ``sqrt(mean_t e_i(t)^2)`` per axis (m).
- Response time (the paper gives no definition; this is the one used): the vehicle
  starts displaced from the reference's first point by the profile's initial offset
  (or the reference steps at ``response_from_s``); the response time of an axis is the
  time from ``response_from_s`` until ``|e_i|`` enters the band ``tolerance_m`` and stays
  in it for at least ``hold_s`` (or to the end of the run). If it never does, the time
  to the end of the run is reported.
- Estimate error RMS: ``sqrt(mean over t and axes (est - truth)^2)``.
- Roughness: the RMS over time and axes of the estimate's finite-difference time
  derivative (units of the estimate per second): the "high-frequency oscillations and
  peaks" of Figs. 4-5 as one number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class TrackingScore:
    md_m: tuple[float, float, float]
    rmse_m: tuple[float, float, float]
    response_time_s: tuple[float, float, float]


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def max_deviation(err: np.ndarray) -> tuple[float, float, float]:
    return _vec(np.max(np.abs(err), axis=0))


def rmse(err: np.ndarray) -> tuple[float, float, float]:
    return _vec(np.sqrt(np.mean(err**2, axis=0)))


def response_time(t: np.ndarray, err_axis: np.ndarray, tolerance_m: float, hold_s: float) -> float:
    """First time (from ``t[0]``) after which ``|err_axis|`` stays within tolerance for
    ``hold_s``, or until the end of the run if that comes sooner; NaN for no samples (a
    track stopped within its first samples: a ground station's LAND at once)."""
    n = len(t)
    if n == 0:
        return math.nan
    out_idx = np.flatnonzero(np.abs(err_axis) > tolerance_m)
    # Each run of in-band samples starts at 0 or just after an out-of-band sample.
    starts = [0] if (out_idx.size == 0 or out_idx[0] > 0) else []
    starts += [int(o) + 1 for o in out_idx if o + 1 < n]
    for start in starts:
        k = np.searchsorted(out_idx, start)
        end = int(out_idx[k]) if k < out_idx.size else n
        if start < end and (end == n or t[end] - t[start] >= hold_s):
            return float(t[start] - t[0])
    return float(t[-1] - t[0])


def tracking_score(
    t: np.ndarray, ref: np.ndarray, pos: np.ndarray, tolerance_m: float, hold_s: float,
    response_from_s: float = 0.0,
) -> TrackingScore:
    """MD and RMSE over the whole run; response time counted from ``response_from_s``."""
    err = pos - ref
    after = t >= response_from_s
    rt = tuple(response_time(t[after], err[after, i], tolerance_m, hold_s) for i in range(3))
    return TrackingScore(max_deviation(err), rmse(err), (rt[0], rt[1], rt[2]))


def estimate_error_rms(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((est - truth) ** 2)))


def roughness(t: np.ndarray, est: np.ndarray) -> float:
    dt = np.diff(t)
    deriv = np.diff(est, axis=0) / dt[:, None]
    return float(np.sqrt(np.mean(deriv**2)))
