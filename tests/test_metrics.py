"""Tracking scores (offboard/metrics.py) on signals whose answers are known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.metrics import response_time, tracking_score


def test_response_time_is_when_the_error_stays_within_tolerance():
    # GIVEN an error of 1 m for 2 s, then 0.05 m (10 Hz samples), tolerance 0.1 m, hold 1 s
    t = np.arange(0.0, 5.0, 0.1)
    err = np.where(t < 2.0 - 1e-9, 1.0, 0.05)
    # THEN the response is at 2.0 s, the first sample inside for good
    assert response_time(t, err, 0.1, 1.0) == pytest.approx(2.0)


def test_a_track_without_samples_after_the_start_scores_no_response_time():
    # GIVEN a track stopped within its first samples (a ground station's LAND at once): two
    #       rows, both before the response window opens at 0 s
    t = np.array([-0.004, -0.002])
    ref = np.zeros((2, 3))
    pos = np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0]])
    score = tracking_score(t, ref, pos, 0.1, 1.0)
    # THEN its RMSE is that of the two rows and its response time is NaN, not an error
    assert score.rmse_m[0] == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    assert all(math.isnan(r) for r in score.response_time_s)
