"""Moving average (eq. 11): exact means, start-up, reset, no drift."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from iiwa_comanip.layers.filter import MovingAverage


def test_start_up_averages_the_samples_received() -> None:
    f = MovingAverage(4)
    np.testing.assert_array_equal(f.update((4.0, 0.0, -1.0)), [4.0, 0.0, -1.0])
    np.testing.assert_array_equal(f.update((2.0, 2.0, 1.0)), [3.0, 1.0, 0.0])
    np.testing.assert_array_equal(f.update((0.0, 4.0, 3.0)), [2.0, 2.0, 1.0])
    assert f.count == 3
    np.testing.assert_array_equal(f.update((2.0, 2.0, 1.0)), [2.0, 2.0, 1.0])
    # window full: the first sample (4, 0, -1) drops out
    np.testing.assert_array_equal(f.update((8.0, 0.0, 3.0)), [3.0, 2.0, 2.0])
    assert f.count == 4


def test_step_response_reaches_the_input_after_k_samples() -> None:
    f = MovingAverage(5, dim=1)
    for _ in range(5):
        f.update((0.0,))
    outs = [float(f.update((1.0,))[0]) for _ in range(6)]
    assert outs == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0, 1.0])


def test_reset_forgets() -> None:
    f = MovingAverage(3)
    for v in ((9.0, 9.0, 9.0), (9.0, 9.0, 9.0), (9.0, 9.0, 9.0), (9.0, 9.0, 9.0)):
        f.update(v)
    f.reset()
    assert f.count == 0
    np.testing.assert_array_equal(f.update((1.0, 2.0, 3.0)), [1.0, 2.0, 3.0])


def test_size_one_is_identity() -> None:
    f = MovingAverage(1)
    for v in ((1.0, 2.0, 3.0), (-4.0, 5.0, 0.5)):
        np.testing.assert_array_equal(f.update(v), v)


def test_no_residue_after_a_huge_sample() -> None:
    """A running sum would keep ~1e-8 of rounding error from a 1e9 sample; the ring recompute keeps none."""
    f = MovingAverage(3, dim=1)
    f.update((1e9,))
    for _ in range(1000):
        out = f.update((1e-3,))
    assert float(out[0]) == 1e-3


@given(st.integers(1, 12), st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
                                    min_size=1, max_size=60))
def test_matches_mean_of_last_k(k: int, samples: list[tuple[float, float, float]]) -> None:
    f = MovingAverage(k)
    for i, s in enumerate(samples):
        out = f.update(s)
        window = np.array(samples[max(0, i + 1 - k):i + 1])
        np.testing.assert_allclose(out, window.mean(axis=0), rtol=0, atol=1e-12)


def test_output_is_a_new_array() -> None:
    f = MovingAverage(2)
    a = f.update((1.0, 1.0, 1.0))
    f.update((3.0, 3.0, 3.0))
    np.testing.assert_array_equal(a, [1.0, 1.0, 1.0])


@pytest.mark.parametrize("size", [0, -1, 2.0, True])
def test_invalid_size(size: object) -> None:
    with pytest.raises(ValueError, match="size"):
        MovingAverage(size)  # type: ignore[arg-type]
