"""How far an autopilot's reported velocity disagrees with its reported position.

Reads the traces that ``offboard fly`` writes (``flight-*.csv``: the state the autopilot
reported, per control tick) and fits, over the TRACK phase, the estimator model of the
bundled plant's ``[sensors]`` (``sitl_plant/physics/sensors.py``)::

    v_reported = (1 + s) R(psi) v + b,   v = d(p_reported)/dt

by linear least squares on ``v_reported - dp/dt = s v + psi J v + b`` (``J``: a quarter
turn from north towards east; ``dp/dt`` by central differences over +-``--span`` ticks).
A consistent estimator gives s = psi = b = 0. For ArduCopter SITL this identifies the
``velocity_scale_error``, ``velocity_rotation_rad`` and ``velocity_bias_m_s`` of
``mission_profiles/ardupilot_sitl/*.toml``.

    python tools/estimator_consistency.py logs/flight-*.csv
"""

from __future__ import annotations

import argparse
import csv
import sys

import numpy as np


def fit(path: str, span: int = 10, min_speed_m_s: float = 1.0) -> dict[str, float]:
    """The fitted ``s``, ``psi`` [rad] and ``b`` [m/s, north and east] of one trace."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "track"]
    if len(rows) < 4 * span:
        raise ValueError(f"{path}: {len(rows)} TRACK rows, too few to fit")
    col = {k: np.array([float(r[k]) for r in rows]) for k in ("t_s", "x_m", "y_m",
                                                              "vx_m_s", "vy_m_s")}
    t, x, y = col["t_s"], col["x_m"], col["y_m"]
    dt = t[2 * span:] - t[:-2 * span]
    ux, uy = (x[2 * span:] - x[:-2 * span]) / dt, (y[2 * span:] - y[:-2 * span]) / dt
    rx = col["vx_m_s"][span:-span] - ux
    ry = col["vy_m_s"][span:-span] - uy
    keep = np.hypot(ux, uy) > min_speed_m_s
    ux, uy, rx, ry = ux[keep], uy[keep], rx[keep], ry[keep]
    n = len(ux)
    # rows: north then east; columns: s, psi, b_north, b_east
    a = np.zeros((2 * n, 4))
    a[:n, 0], a[n:, 0] = ux, uy
    a[:n, 1], a[n:, 1] = -uy, ux
    a[:n, 2] = 1.0
    a[n:, 3] = 1.0
    (s, psi, bn, be), *_ = np.linalg.lstsq(a, np.r_[rx, ry], rcond=None)
    speed = float(np.mean(np.hypot(ux, uy)))
    return {"s": float(s), "psi_rad": float(psi), "b_north_m_s": float(bn),
            "b_east_m_s": float(be), "speed_m_s": speed, "samples": n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("traces", nargs="+", help="flight-*.csv traces of offboard fly")
    ap.add_argument("--span", type=int, default=10, help="central-difference half width, "
                    "in ticks (default 10)")
    args = ap.parse_args(argv)
    fits = []
    for path in args.traces:
        r = fit(path, args.span)
        fits.append(r)
        print(f"{path}: speed {r['speed_m_s']:.2f} m/s, s {r['s']:+.4f}, psi "
              f"{r['psi_rad']:+.4f} rad, b {r['b_north_m_s']:+.3f} {r['b_east_m_s']:+.3f} m/s")
    if len(fits) > 1:
        mean = {k: float(np.mean([f[k] for f in fits])) for k in fits[0]}
        print(f"mean of {len(fits)}: s {mean['s']:+.4f}, psi {mean['psi_rad']:+.4f} rad, "
              f"b {mean['b_north_m_s']:+.3f} {mean['b_east_m_s']:+.3f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
