"""The pooled honesty checks' intervals over resampled series (``series_intervals``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from metrology.validate import (
    QuantityErrors,
    _weighted_median,
    format_series_intervals,
    pool_quantities,
    series_intervals,
)


def _series(errors: np.ndarray, expanded_u: np.ndarray) -> list[QuantityErrors]:
    theta = np.linspace(0.0, 300.0, errors.size)
    return [QuantityErrors("tip x (mm)", "full", theta, errors, expanded_u)]


def _gaussian_series(n_series: int, rng: np.random.Generator) -> list[list[QuantityErrors]]:
    """Errors with a part drawn once per series (sd 0.9) and one per frame (sd 0.436),
    reported with the exact u (1.0): honest by construction."""
    frames = 30
    series = []
    for _ in range(n_series):
        errors = rng.normal(0.0, 0.9) + rng.normal(0.0, math.sqrt(1.0 - 0.9**2), frames)
        series.append(_series(errors, np.full(frames, 2.0)))
    return series


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=12),
    counts=st.lists(st.lists(st.integers(0, 3), min_size=12, max_size=12), min_size=1, max_size=4),
)
def test_weighted_median_is_the_median_of_the_values_repeated(values, counts):
    values = np.sort(np.asarray(values))
    counts = np.asarray(counts)[:, : values.size]
    counts[:, 0] += 1  # every row holds at least one value
    expected = [np.median(np.repeat(values, row)) for row in counts]
    np.testing.assert_allclose(_weighted_median(values, counts), expected)


def test_the_point_values_are_the_pooled_summary():
    rng = np.random.default_rng(1)
    per_series = _gaussian_series(6, rng)
    per_series[2][0].error[3] = np.nan  # a frame without a number is left out
    (interval,) = series_intervals(per_series, n_resamples=200)
    summary = pool_quantities(per_series)[0].summary()
    assert interval.coverage == pytest.approx(summary["coverage"])
    assert interval.u_ratio == pytest.approx(summary["u_ratio"])
    low, high = interval.u_ratio_interval
    assert low <= interval.u_ratio <= high


def test_identical_series_leave_nothing_to_resample():
    rng = np.random.default_rng(2)
    one = _gaussian_series(1, rng)[0]
    (interval,) = series_intervals([one, one, one, one], n_resamples=200)
    assert interval.coverage_interval == pytest.approx((interval.coverage,) * 2)
    assert interval.u_ratio_interval == pytest.approx((interval.u_ratio,) * 2)


def test_the_ratio_interval_holds_an_honest_us_ratio_as_often_as_it_claims():
    # With the exact u the pooled error is Gaussian with sd u: in the limit median U
    # / median |error| is 2 / 0.674 = 2.97. Over 60 runs of 16 series each, most of
    # each error drawn once per series, a 90 % interval should hold it in about 54
    # (binomial sd 2.3): it did in 55. Resampling frames instead of series, which
    # ignores the part drawn once per series, held it in 24. (The coverage's interval
    # cannot reach beyond what the series show: where every series happens to be
    # within U it is [1, 1], so it is not checked here.)
    ideal_ratio = 2.0 / norm.ppf(0.75)
    rng = np.random.default_rng(4)
    held = 0
    for _ in range(60):
        (interval,) = series_intervals(_gaussian_series(16, rng), n_resamples=400, seed=5)
        low, high = interval.u_ratio_interval
        held += low <= ideal_ratio <= high
    assert held >= 48, held


def test_the_intervals_narrow_as_one_over_the_root_of_the_series():
    rng = np.random.default_rng(6)
    widths = {}
    for n_series in (16, 256):
        runs = [
            series_intervals(_gaussian_series(n_series, rng), n_resamples=400)[0] for _ in range(5)
        ]
        widths[n_series] = np.median([r.u_ratio_interval[1] - r.u_ratio_interval[0] for r in runs])
    # 16 times the series: a quarter of the width.
    assert 2.5 < widths[16] / widths[256] < 6.0, widths


def test_one_series_has_no_interval():
    with pytest.raises(ValueError, match="two series"):
        series_intervals([_series(np.zeros(3), np.ones(3))])


def test_the_table_names_every_quantity_and_its_interval():
    rng = np.random.default_rng(3)
    intervals = series_intervals(_gaussian_series(5, rng), n_resamples=100)
    text = format_series_intervals(intervals, 5)
    assert "resampling the 5 series" in text and "tip x (mm)" in text
    low, high = intervals[0].u_ratio_interval
    assert f"{low:.2f}-{high:.2f}" in text
    assert not math.isnan(intervals[0].u_ratio)


def test_the_per_frame_ratio_stays_at_an_exact_us_value_as_u_varies_between_frames():
    # An exact u that varies between frames (evenly in log over a factor of 10) with
    # a Gaussian error: the median of each frame's U / |error| is 2 / 0.674 = 2.97
    # whatever the spread, while the pooled medians' ratio grows with it (3.26 in
    # the limit for this spread: the median U then falls between frames whose
    # errors are of other sizes).
    rng = np.random.default_rng(7)
    per_series = []
    for _ in range(20):
        u = np.exp(rng.uniform(0.0, math.log(10.0), 2000))
        per_series.append(_series(u * rng.standard_normal(u.size), 2.0 * u))
    (interval,) = series_intervals(per_series, n_resamples=200)
    ideal_ratio = 2.0 / norm.ppf(0.75)
    assert interval.frame_ratio == pytest.approx(ideal_ratio, rel=0.03)
    assert interval.u_ratio == pytest.approx(3.26, rel=0.03)
    assert interval.u_ratio_interval[0] > ideal_ratio * 1.05
