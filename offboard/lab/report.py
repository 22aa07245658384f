"""The campaign report: paired comparisons per regime (markdown) and the regime map (PNG).

``write_report(store, out_dir)`` reads every run of the store, compares ``proposed`` with
``tc_eso`` and with ``pid`` (the pairs present) per profile and regime on each figure of
``offboard.lab.stats``, and writes ``report.md``; when the regimes vary over two profile
keys it also draws ``regime_map.png``: the ANESO/ESO ratio of the steady-state horizontal
RMSE over those two keys, each cell annotated with the ratio and its 95 % interval, cells
where the interval contains 1 hatched ("n.s.").
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from offboard.lab.campaign import ResultStore, iter_regimes
from offboard.lab.stats import FIGURE_FUNCS, Ratio, compare, regime_label

PAIRS = (("proposed", "tc_eso"), ("proposed", "pid"), ("tc_eso", "pid"))


def comparisons(rows: Sequence[Mapping[str, Any]], **kw: Any
                ) -> list[tuple[str, str, list[Ratio]]]:
    """(profile, overrides JSON, ratios) per regime."""
    out = []
    for profile, overrides, group in iter_regimes(rows):
        ratios = [r for a, b in PAIRS for fig in FIGURE_FUNCS
                  if (r := compare(group, a, b, fig, **kw)) is not None]
        out.append((profile, overrides, ratios))
    return out


def write_report(store_path: str | Path, out_dir: str | Path, title: str = "") -> list[Path]:
    """``report.md`` (and ``regime_map.png`` when it applies) in ``out_dir``."""
    store = ResultStore(store_path)
    try:
        rows = store.rows()
    finally:
        store.close()
    if not rows:
        raise ValueError(f"{store_path}: no runs stored")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = comparisons(rows)
    seeds = sorted({r["seed"] for r in rows})
    lines = [f"# Campaign report{': ' + title if title else ''}", "",
             f"{len(rows)} runs from `{store_path}`; seeds {seeds[0]}..{seeds[-1]} "
             f"({len(seeds)}), paired by seed within each regime (same wind and sensor "
             "errors for every controller). Ratios are of means over the pairs, 95 % "
             "percentile-bootstrap intervals over pairs (10,000 resamples); * = the "
             "interval excludes 1.", ""]
    for profile, overrides, ratios in table:
        lines += [f"## {profile}: {regime_label(overrides)}", "",
                  "| comparison | figure | ratio | 95 % CI | n | lower in | |",
                  "|---|---|---|---|---|---|---|"]
        for r in ratios:
            lines.append(f"| {r.a} / {r.b} | {r.figure} | {r.ratio:.3f} | "
                         f"[{r.low:.3f}, {r.high:.3f}] | {r.n} | {r.wins:.0%} | "
                         f"{'*' if r.significant else 'n.s.'} |")
        lines.append("")
    paths = [out / "report.md"]
    png = _regime_map(table, out / "regime_map.png")
    if png is not None:
        lines += ["## Regime map", "", f"![regime map]({png.name})", ""]
        paths.append(png)
    paths[0].write_text("\n".join(lines))
    return paths


def _regime_map(table, path: Path, figure: str = "ss_rmse_xy_m") -> Path | None:
    """Heat map of proposed/tc_eso ``figure`` over the two keys the regimes vary."""
    regimes = [(json.loads(o), ratios) for _p, o, ratios in table]
    if len({p for p, _o, _r in table}) != 1 or not regimes:
        return None
    names = sorted(regimes[0][0])
    if any(sorted(o) != names for o, _ in regimes):
        return None
    keys = [k for k in names if len({json.dumps(o[k]) for o, _ in regimes}) > 1]
    if len(keys) != 2:  # the map needs exactly two keys that vary (others held fixed)
        return None
    cells: dict[tuple[Any, Any], Ratio] = {}
    for o, ratios in regimes:
        r = next((r for r in ratios if (r.a, r.b, r.figure) == ("proposed", "tc_eso", figure)),
                 None)
        if r is not None:
            cells[(o[keys[0]], o[keys[1]])] = r
    if not cells:
        return None
    fixed = ", ".join(f"{k} = {regimes[0][0][k]}" for k in names if k not in keys)
    import numpy as np

    from offboard.lab.plots import _pyplot

    plt = _pyplot()

    xs = sorted({k[0] for k in cells})
    ys = sorted({k[1] for k in cells})
    grid = np.full((len(ys), len(xs)), np.nan)
    for (x, y), r in cells.items():
        grid[ys.index(y), xs.index(x)] = r.ratio
    span = min(0.25, max(0.05, float(np.nanmax(np.abs(grid - 1.0)))))  # beyond: saturated
    fig, ax = plt.subplots(figsize=(1.9 * len(xs) + 2.5, 1.2 * len(ys) + 2.0))
    im = ax.imshow(grid, origin="lower", cmap="RdBu_r", vmin=1 - span, vmax=1 + span)
    for (x, y), r in cells.items():
        i, j = ys.index(y), xs.index(x)
        ax.text(j, i, f"{r.ratio:.3f}\n[{r.low:.3f}, {r.high:.3f}]"
                + ("" if r.significant else "\nn.s."), ha="center", va="center", fontsize=8)
        if not r.significant:
            ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="//",
                                       edgecolor="0.5", linewidth=0))
    ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
    ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
    ax.set_xlabel(keys[0])
    ax.set_ylabel(keys[1])
    ax.set_title(f"proposed (ANESO) / tc_eso (ESO): {figure}" + (f" ({fixed})" if fixed
                 else "") + "\n< 1: ANESO better; hatched: 95 % CI contains 1", fontsize=9)
    fig.colorbar(im, ax=ax, label="ratio of means")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
