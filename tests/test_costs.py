"""The shared link likelihood: each term behaves as its docstring says."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flowtrack import costs
from flowtrack.layout import Layout

MODEL = costs.LinkModel()


def _layout(n_lanes=2):
    import pandas as pd

    lines = n_lanes + 1
    return Layout.from_frame(
        pd.DataFrame(
            {
                "sensor_id": [f"s{j}_{i}" for j in range(lines) for i in range(2)],
                "x_m": np.tile([0.0, 15.0], lines),
                "y_m": np.repeat(np.arange(lines) * 3.5, 2),
            }
        )
    )


def test_time_loglik_peaks_at_prediction_and_is_a_density():
    grid = np.linspace(-1.0, 3.0, 40001)
    ll = costs.time_loglik(MODEL, grid, 1.0, 0.01)
    assert grid[np.argmax(ll)] == pytest.approx(1.0, abs=1e-4)
    assert np.trapezoid(np.exp(ll), grid) == pytest.approx(1.0, rel=1e-6)


def test_side_probabilities_sum_to_one_over_readings():
    for lane, line in [(0, 0), (0, 1), (1, 1), (1, 2)]:
        total = sum(costs.side_probability(MODEL, lane, line, s) for s in (-1, 0, 1))
        assert total == pytest.approx(1.0)
    # A line not bounding the lane sees the vehicle only rarely.
    far = sum(costs.side_probability(MODEL, 0, 2, s) for s in (-1, 0, 1))
    assert far == pytest.approx(MODEL.p_far_line)


def test_lane_loglik_prefers_consistent_side_and_tracks_lane_changes():
    prob = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # Line-1 sensor: lane 0 vehicle expected on its right (side -1).
    ll, lane = costs.lane_loglik(
        MODEL, prob, np.array([1, 1, 1]), np.array([-1, 1, 1]), np.full(3, 15.0)
    )
    assert ll[0] > ll[1]
    assert list(lane) == [0, 0, 1]  # a wrong side reading is likelier than a lane change
    long_hop = costs.lane_loglik(
        MODEL, prob[:1], np.array([2]), np.array([-1]), np.array([3000.0])
    )[1]
    assert list(long_hop) == [1]


def test_detection_lane_prob():
    geo = _layout(2)
    p = costs.detection_lane_prob(
        MODEL, geo, np.array([0, 1, 1, 1, 2]), np.array([1, -1, 1, 0, -1])
    )
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    assert p[0, 0] > 0.95 and p[4, 1] > 0.95
    assert p[1, 0] > 0.9 and p[2, 1] > 0.9
    np.testing.assert_allclose(p[3], [0.5, 0.5])


@given(st.floats(0.05, 5.0), st.floats(-2.0, 2.0))
def test_signature_terms_favour_a_match(occ, shift):
    match = costs.occupancy_loglik(MODEL, occ, np.log(occ))
    other = costs.occupancy_loglik(MODEL, occ, np.log(occ) + shift)
    assert match >= other
    s_match = costs.strength_loglik(MODEL, 5.0, 5.0, True)
    s_other = costs.strength_loglik(MODEL, 5.0, 5.0 + shift, True)
    assert s_match >= s_other
    assert costs.strength_loglik(MODEL, 5.0, 5.0, True) > costs.strength_loglik(
        MODEL, 5.0, 5.0, False
    )


def test_misses_entries_and_exits_order_sensibly():
    d = costs.detect_loglik(MODEL, np.arange(4))
    assert np.all(np.diff(d) < 0)
    edge, mid = costs.entry_loglik(MODEL, np.array([0, 0]), np.array([True, False]))
    assert edge - mid == pytest.approx(-np.log(MODEL.p_break))
    lo, hi = costs.travel_time_bounds(MODEL, np.array([0.0, 15.0]))
    assert lo[0] < 0 < hi[0]
    assert lo[1] == pytest.approx(15.0 / MODEL.v_max_mps - 4 * np.sqrt(2) * MODEL.sigma_time_s)


def test_link_loglik_total_is_the_sum_of_terms():
    n = 3
    frame = costs.link_loglik(
        MODEL,
        dt_s=np.array([0.75, 0.9, 0.0]),
        mean_s=np.full(n, 0.75),
        var_s2=np.full(n, 0.01),
        source_lane_prob=np.tile([1.0, 0.0], (n, 1)),
        line=np.array([0, 1, 1]),
        side=np.array([1, -1, -1]),
        dx_m=np.array([15.0, 15.0, 0.0]),
        n_missed=np.array([0, 1, 0]),
        occupancy_s=np.full(n, 0.3),
        predicted_log_occupancy=np.log(np.full(n, 0.3)),
        log_strength=np.full(n, 5.0),
        predicted_log_strength=np.full(n, 5.0),
        same_line=np.array([True, False, False]),
    )
    terms = frame[["time", "lane", "occupancy", "strength", "detect"]].sum(axis=1)
    np.testing.assert_allclose(frame["total"], terms - MODEL.log_false_density)
    assert frame["total"].iloc[0] > frame["total"].iloc[1]


def test_fit_without_tracks_returns_base():
    import pandas as pd

    feats = pd.DataFrame(
        {
            c: []
            for c in (
                "sensor",
                "x_m",
                "line",
                "t_on",
                "t_off",
                "occupancy_s",
                "log_strength",
                "side",
                "lane",
                "occupancy_speed_mps",
            )
        }
    )
    assert costs.fit_link_model(feats, _layout(), np.array([])) == MODEL
