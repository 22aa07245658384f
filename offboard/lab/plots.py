"""Figures like the paper's: trajectory (Fig. 6a), tracking error (6b), velocity and
acceleration (7), d_f estimates (4) and d_l estimates (5), as PNG files.

Takes one trace per controller, each an object with the attributes of
``sitl_plant.lockstep.ClosedLoopTrace`` (a flight log's trace has the same ones), so
``offboard evaluate --plots`` and ``offboard plot LOG`` draw the same figures.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

LABELS = {"pid": "PID", "tc_eso": "TC + ESO (ESO)", "proposed": "Proposed (ANESO)"}
COLORS = {"pid": "tab:orange", "tc_eso": "tab:blue", "proposed": "tab:red"}
AXES = ("x (north)", "y (east)", "z (down)")


def _pyplot():
    """matplotlib's pyplot (headless), or ImportError saying which extra installs it."""
    try:
        import matplotlib
    except ImportError:
        raise ImportError("the plots need matplotlib, which the companion's install leaves "
                          "out: pip install 'aneso-offboard[lab]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(traces: Mapping[str, Any], out_dir: str | Path, title: str = "") -> list[Path]:
    """Write the five figures into ``out_dir``; returns the paths written."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    any_trace = next(iter(traces.values()))
    # Fig. 6a: trajectory, east on the horizontal axis and north up (a map).
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.plot(any_trace.ref_position_m[:, 1], any_trace.ref_position_m[:, 0], "k--", lw=1.2,
            label="reference")
    for name, tr in traces.items():
        ax.plot(tr.position_m[:, 1], tr.position_m[:, 0], color=COLORS.get(name), lw=1.0,
                label=LABELS.get(name, name))
    ax.set_xlabel("east y [m]")
    ax.set_ylabel("north x [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"Fig. 6a: trajectory {title}".strip())
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    save(fig, "fig6a_trajectory.png")

    # Fig. 6b: tracking error per axis.
    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(8.0, 6.4))
    for i, ax in enumerate(axs):
        for name, tr in traces.items():
            ax.plot(tr.t_s, tr.position_m[:, i] - tr.ref_position_m[:, i],
                    color=COLORS.get(name), lw=0.8, label=LABELS.get(name, name))
        ax.set_ylabel(f"e_{AXES[i][0]} [m]")
        ax.grid(alpha=0.3)
    axs[0].set_title(f"Fig. 6b: tracking error {title}".strip())
    axs[0].legend(fontsize=8, ncol=3)
    axs[-1].set_xlabel("time [s]")
    save(fig, "fig6b_tracking_error.png")

    # Fig. 7: speed and acceleration magnitude.
    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(8.0, 5.6))
    axs[0].plot(any_trace.t_s, np.linalg.norm(any_trace.ref_velocity_m_s, axis=1), "k--",
                lw=1.2, label="reference")
    axs[1].plot(any_trace.t_s, np.linalg.norm(any_trace.ref_acceleration_m_s2, axis=1), "k--",
                lw=1.2, label="reference")
    for name, tr in traces.items():
        axs[0].plot(tr.t_s, np.linalg.norm(tr.velocity_m_s, axis=1), color=COLORS.get(name),
                    lw=0.8, label=LABELS.get(name, name))
        axs[1].plot(tr.t_s, np.linalg.norm(tr.acceleration_m_s2, axis=1),
                    color=COLORS.get(name), lw=0.6, label=LABELS.get(name, name))
    axs[0].set_ylabel("|v| [m/s]")
    axs[1].set_ylabel("|a| [m/s^2]")
    axs[1].axhline(2 * 9.80665, color="gray", lw=0.6, ls=":")
    axs[1].text(any_trace.t_s[0], 2 * 9.80665, " 2 g", va="bottom", fontsize=8, color="gray")
    for ax in axs:
        ax.grid(alpha=0.3)
    axs[0].set_title(f"Fig. 7: velocity and acceleration {title}".strip())
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("time [s]")
    save(fig, "fig7_velocity_acceleration.png")

    # Figs. 4 and 5: estimates vs truth (observer-based controllers only).
    for fig_name, t_attr, hat_attr, true_attr, unit, sym in (
        ("fig4_d_f.png", "t_s", "d_f_hat_n", "d_f_true_n", "N", "d_f"),
        ("fig5_d_l.png", "t_inner_s", "d_l_hat_rad_s2", "d_l_true_rad_s2", "rad/s^2", "d_l"),
    ):
        observed = {n: tr for n, tr in traces.items()
                    if getattr(tr, hat_attr, None) is not None}
        if not observed:
            continue
        # Left: the whole run; right: a 2 s window in the middle, where the ESO's
        # high-frequency oscillation and peaks against ANESO's smoothness are visible.
        fig, axs = plt.subplots(3, 2, figsize=(11.0, 6.8), sharex="col",
                                gridspec_kw={"width_ratios": [2.2, 1.0]})
        ref_tr = next(iter(observed.values()))
        t_ref = getattr(ref_tr, t_attr)
        mid = 0.5 * (t_ref[0] + t_ref[-1])
        win = (t_ref >= mid - 1.0) & (t_ref <= mid + 1.0)
        for i in range(3):
            for col, sel in ((0, slice(None)), (1, win)):
                ax = axs[i, col]
                truth = getattr(ref_tr, true_attr, None)
                if truth is not None:  # a flight log has no truth
                    ax.plot(t_ref[sel], truth[sel, i], color="0.3", lw=0.7, label="truth")
                for name, tr in observed.items():
                    t = getattr(tr, t_attr)
                    keep = sel if col == 0 else (t >= mid - 1.0) & (t <= mid + 1.0)
                    ax.plot(t[keep], getattr(tr, hat_attr)[keep, i], color=COLORS.get(name),
                            lw=0.8 if col else 0.6, alpha=0.9, label=LABELS.get(name, name))
                ax.grid(alpha=0.3)
            axs[i, 0].set_ylabel(f"{sym},{AXES[i][0]} [{unit}]")
        num = "4" if sym == "d_f" else "5"
        axs[0, 0].set_title(f"Fig. {num}: {sym} estimates, ANESO vs ESO vs truth {title}".strip(),
                            fontsize=10)
        axs[0, 1].set_title(f"zoom {mid - 1.0:.1f} .. {mid + 1.0:.1f} s", fontsize=10)
        axs[0, 0].legend(fontsize=8, ncol=3)
        axs[-1, 0].set_xlabel("time [s]")
        axs[-1, 1].set_xlabel("time [s]")
        save(fig, fig_name)
    return written


class FlightTrace:
    """A flight's controller trace (``offboard fly`` CSV) with ClosedLoopTrace's attributes.

    Positions are the companion's estimates (there is no truth in flight); ``d_f_true_n``
    and the rotational-loop series are absent.
    """

    d_f_true_n = None
    t_inner_s = None
    d_l_hat_rad_s2 = None
    d_l_true_rad_s2 = None

    def __init__(self, path: str | Path, phases: tuple[str, ...] = ("track",)) -> None:
        import csv

        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if not phases or r["phase"] in phases]
        if not rows:
            raise ValueError(f"{path}: no trace rows in phases {', '.join(phases)}")

        def cols(*names: str) -> np.ndarray:
            return np.array([[float(r[n]) for n in names] for r in rows])

        t = cols("t_s")[:, 0]
        self.t_s = t - t[0]  # seconds since the first plotted row
        self.ref_position_m = cols("ref_x_m", "ref_y_m", "ref_z_m")
        self.ref_velocity_m_s = cols("ref_vx_m_s", "ref_vy_m_s", "ref_vz_m_s")
        self.ref_acceleration_m_s2 = cols("ref_ax_m_s2", "ref_ay_m_s2", "ref_az_m_s2")
        self.position_m = cols("x_m", "y_m", "z_m")
        self.velocity_m_s = cols("vx_m_s", "vy_m_s", "vz_m_s")
        self.acceleration_m_s2 = cols("ax_m_s2", "ay_m_s2", "az_m_s2")
        d_f = cols("d_fx_n", "d_fy_n", "d_fz_n")
        self.d_f_hat_n = None if np.isnan(d_f).all() else d_f
