"""The clock-outlier mixture of the time term and the search window derived from it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flowtrack import costs
from flowtrack.costs import LinkModel


def test_outlier_mixture_has_heavier_tails_and_is_a_density():
    model = LinkModel()
    gaussian = replace(model, p_time_outlier=0.0)
    grid = np.linspace(-2.0, 4.0, 60001)
    ll = costs.time_loglik(model, grid, 1.0, 0.001)
    assert np.trapezoid(np.exp(ll), grid) == pytest.approx(1.0, rel=1e-6)
    near, far = 1.0 + 0.01, 1.0 + 0.3  # a clock outlier on top of the usual noise
    assert costs.time_loglik(model, near, 1.0, 0.001) == pytest.approx(
        costs.time_loglik(gaussian, near, 1.0, 0.001), abs=0.02
    )
    assert (
        costs.time_loglik(model, far, 1.0, 0.001)
        > costs.time_loglik(gaussian, far, 1.0, 0.001) + 5.0
    )


@pytest.mark.parametrize("p_out", [0.0, 0.01, 0.2])
def test_time_window_contains_every_time_above_the_bound(p_out):
    model = replace(LinkModel(), p_time_outlier=p_out)
    var = np.array([1e-4, 0.01, 0.5, 0.01])
    bound = np.array([-3.0, -8.0, -2.0, 50.0])
    half = costs.time_window(model, var, bound)
    assert np.isnan(half[3])  # no time scores 50 nats
    for v, b, h in zip(var[:3], bound[:3], half[:3], strict=True):
        r = np.linspace(-3 * h, 3 * h, 20001)
        above = costs.time_loglik(model, r, 0.0, v) >= b
        assert above.any() and np.abs(r[above]).max() <= h
