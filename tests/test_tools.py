"""The maintainers' tools in ``tools/`` that the README's figures come from."""

from __future__ import annotations

import csv
import math

import pytest

from tools.estimator_consistency import fit


def test_estimator_consistency_recovers_a_known_velocity_error(tmp_path):
    # GIVEN a trace of a circle (R 10 m, 7 m/s, ccw from north towards east, 200 Hz)
    #       whose reported velocity is (1 + 0.01) R(-0.004) v + (-0.01, 0.02) m/s, with
    #       the position exact, plus a take-off row that must be ignored
    s, psi, b = 0.01, -0.004, (-0.01, 0.02)
    w = 0.7
    path = tmp_path / "flight.csv"
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["t_s", "phase", "x_m", "y_m", "vx_m_s", "vy_m_s"])
        out.writerow([0.0, "takeoff", 0.0, 0.0, 9.0, 9.0])
        for k in range(2000):
            t = 1.0 + k / 200.0
            x, y = 10.0 * math.cos(w * t), 10.0 * math.sin(w * t)
            vx, vy = -7.0 * math.sin(w * t), 7.0 * math.cos(w * t)
            c, sn = (1 + s) * math.cos(psi), (1 + s) * math.sin(psi)
            out.writerow([t, "track", x, y, c * vx - sn * vy + b[0], sn * vx + c * vy + b[1]])
    # WHEN fitted
    r = fit(str(path))
    # THEN the model's parameters come back (the central difference over +-50 ms shortens
    #      the chord of the circle by (w 0.05)^2 / 6 = 2e-4 of the speed: within 3e-4)
    assert r["s"] == pytest.approx(s, abs=3e-4)
    assert r["psi_rad"] == pytest.approx(psi, abs=1e-4)
    assert (r["b_north_m_s"], r["b_east_m_s"]) == pytest.approx(b, abs=1e-3)
    assert r["speed_m_s"] == pytest.approx(7.0, rel=1e-3)
