"""Paired comparisons of controllers over a campaign, with bootstrap confidence intervals.

Runs are paired by (profile, regime, seed): both controllers met the same wind, noise and
outliers. For a figure ``f`` (e.g. the horizontal RMSE) the comparison of controller A
with B is the ratio of means ``mean(f_A) / mean(f_B)`` over the pairs; its confidence
interval is the percentile bootstrap over pairs (resampling seeds with replacement,
``n_boot`` times, fixed generator seed so a report is reproducible). A ratio is called
significant when the interval excludes 1. ``wins`` is the fraction of pairs where A's
figure is the lower one.

Figures compared (per run, from the ``runs`` table of ``offboard.lab.campaign``):
``rmse_xy_m`` = sqrt(rmse_x^2 + rmse_y^2), ``ss_rmse_xy_m`` the same over the steady
state, ``d_f_error_rms_n`` and ``d_f_roughness_n_s`` (the observers' estimate of the
disturbance force: error against the plant's truth, and its roughness).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

FIGURE_FUNCS: dict[str, Callable[[Mapping[str, Any]], float | None]] = {
    "rmse_xy_m": lambda r: math.hypot(r["rmse_x_m"], r["rmse_y_m"]),
    "ss_rmse_xy_m": lambda r: math.hypot(r["ss_rmse_x_m"], r["ss_rmse_y_m"]),
    "d_f_error_rms_n": lambda r: r["d_f_error_rms_n"],
    "d_f_roughness_n_s": lambda r: r["d_f_roughness_n_s"],
}


@dataclass(frozen=True)
class Ratio:
    """``a / b`` of the means of a figure over ``n`` pairs, with its bootstrap interval."""

    a: str
    b: str
    figure: str
    n: int
    ratio: float
    low: float
    high: float
    level: float
    wins: float  # fraction of pairs where a's figure is lower

    @property
    def significant(self) -> bool:
        return self.high < 1.0 or self.low > 1.0

    def describe(self) -> str:
        sig = "significant" if self.significant else "not significant"
        return (f"{self.figure} {self.a}/{self.b} = {self.ratio:.3f} "
                f"[{self.low:.3f}, {self.high:.3f}] ({self.level:.0%} CI, n = {self.n}, "
                f"{sig}; {self.a} lower in {self.wins:.0%} of pairs)")


def paired_ratio(a: Sequence[float], b: Sequence[float], *, n_boot: int = 10000,
                 level: float = 0.95, seed: int = 0) -> tuple[float, float, float, float]:
    """(ratio of means, CI low, CI high, wins) for paired samples ``a[i]``, ``b[i]``."""
    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"need >= 2 pairs of equal length, got {x.size} and {y.size}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_boot, x.size))
    boot = x[idx].mean(axis=1) / y[idx].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(boot, [tail, 1.0 - tail])
    return float(x.mean() / y.mean()), float(low), float(high), float(np.mean(x < y))


def pairs(rows: Sequence[Mapping[str, Any]], a: str, b: str, figure: str
          ) -> tuple[list[float], list[float]]:
    """The figure of ``a`` and ``b`` for every seed both ran (rows of one regime)."""
    f = FIGURE_FUNCS[figure]
    by = {(r["controller"], r["seed"]): r for r in rows}
    seeds = sorted(s for c, s in by if c == a and (b, s) in by)
    xa = [f(by[(a, s)]) for s in seeds]
    xb = [f(by[(b, s)]) for s in seeds]
    keep = [i for i in range(len(seeds)) if xa[i] is not None and xb[i] is not None]
    return [xa[i] for i in keep], [xb[i] for i in keep]


def compare(rows: Sequence[Mapping[str, Any]], a: str, b: str, figure: str,
            **kw: Any) -> Ratio | None:
    """The paired ratio of ``figure`` for ``a`` vs ``b`` over ``rows`` (one regime), or
    None when fewer than 2 pairs have it (e.g. PID has no disturbance estimate)."""
    xa, xb = pairs(rows, a, b, figure)
    if len(xa) < 2:
        return None
    ratio, low, high, wins = paired_ratio(xa, xb, **kw)
    return Ratio(a, b, figure, len(xa), ratio, low, high, kw.get("level", 0.95), wins)


def regime_label(overrides_json: str) -> str:
    o = json.loads(overrides_json)
    return ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}"
                     for k, v in o.items()) or "profile as written"
