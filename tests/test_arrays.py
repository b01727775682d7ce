"""Small NumPy helpers (flowtrack._arrays)."""

import numpy as np
import pandas as pd
import pytest

from flowtrack._arrays import running_median


@pytest.mark.parametrize("window", [1, 2, 5, 9, 20, 21])
def test_the_running_median_is_pandas_centred_rolling_median(window):
    # Runs shorter than the window, of one value, ties and missing values, as a sensor's
    # residuals and occupancy speeds come.
    rng = np.random.default_rng(window)
    by = np.repeat(np.arange(7), [1, 3, 40, 2, 25, 60, 9])
    values = np.round(rng.normal(0.0, 0.05, by.size) / 0.0066) * 0.0066
    values[rng.random(by.size) < 0.05] = np.nan
    expected = (
        pd.Series(values)
        .groupby(by)
        .rolling(window, center=True, min_periods=1)
        .median()
        .to_numpy()
    )
    np.testing.assert_array_equal(running_median(values, by, window), expected)


def test_the_running_median_of_nothing_is_empty():
    assert running_median(np.zeros(0), np.zeros(0, dtype=np.int64), 5).size == 0
