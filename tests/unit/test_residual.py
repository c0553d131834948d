"""RestResidual: the running wrench at rest of each arm (issue 18 item 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iiwa_comanip.runtime.residual import RestResidual

Q = np.zeros(7)


def test_mean_of_the_first_window_then_an_exponential_average() -> None:
    r = RestResidual(["left"], window_samples=50)
    rng = np.random.default_rng(1)
    w = rng.normal(0.0, 1.0, (50, 6))
    for row in w:
        r.update("left", Q, row[:3], row[3:])
    e = r.estimate("left")
    assert e is not None and e.samples == 50
    np.testing.assert_allclose(e.force_n + e.torque_nm, w.mean(axis=0), atol=1e-12)
    # a step from the mean to 1: after N more samples the estimate has moved 1 - (1 - 1/N)^N of the way
    start = np.array(e.force_n)
    for _ in range(50):
        r.update("left", Q, np.ones(3), np.ones(3))
    moved = (np.array(r.estimate("left").force_n) - start) / (1.0 - start)
    np.testing.assert_allclose(moved, 1.0 - (1.0 - 1.0 / 50) ** 50, rtol=1e-9)
    assert r.estimate("left").samples == 100


def test_a_new_pose_starts_over_a_jitter_does_not() -> None:
    r = RestResidual(["left", "right"], window_samples=10, still_tol_rad=0.005)
    for k in range(20):
        r.update("left", Q + 0.002 * (-1) ** k, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0])   # 4 mrad apart
    assert r.estimate("left").samples == 20
    q2 = Q.copy()
    q2[3] += 0.01
    r.update("left", q2, [5.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    e = r.estimate("left")
    assert e.samples == 1 and e.force_n == (5.0, 0.0, 0.0)
    assert r.estimate("right") is None


def test_non_finite_values_are_never_averaged() -> None:
    r = RestResidual(["left"], window_samples=10)
    r.update("left", Q, [1.0, 2.0, 2.0], [0.0, 0.0, 0.0])
    r.update("left", Q, [math.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert r.estimate("left") is None
    assert r.last("left").force_norm_n == pytest.approx(3.0)
    r.update("left", Q, [0.0, 3.0, 4.0], [0.0, 0.0, 0.0])
    assert r.estimate("left").force_norm_n == pytest.approx(5.0) and r.estimate("left").samples == 1


def test_status_fields_and_the_summary_keeps_the_last_estimate() -> None:
    r = RestResidual(["left", "right"])
    assert r.as_dict() == {"left": None, "right": None} and r.summary() == {"left": None, "right": None}
    r.update("left", Q, [0.3, -0.4, 0.0], [0.1, 0.2, 0.3])
    d = r.as_dict()
    assert d["right"] is None
    assert d["left"] == {"force_n": [0.3, -0.4, 0.0], "torque_nm": [0.1, 0.2, 0.3], "force_norm_n": 0.5,
                         "samples": 1}
    r.reset()
    assert r.as_dict() == {"left": None, "right": None}
    assert r.summary()["left"] == d["left"]


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        RestResidual(["left"], window_samples=0)
    with pytest.raises(ValueError):
        RestResidual(["left"], still_tol_rad=0.0)
