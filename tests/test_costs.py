"""The shared link likelihood: each term behaves as its docstring says; lane moves, lane
posterior, uninformative signatures, timing noise, and parameter estimation from truth."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from roadcase import make_case

from flowtrack import costs, features, layout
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
    terms = frame[["time", "lane", "occupancy", "strength", "detect", "merged"]].sum(axis=1)
    np.testing.assert_allclose(frame["total"], terms - MODEL.log_false_density)
    assert frame["total"].iloc[0] > frame["total"].iloc[1]
    # No speed given: no link is read as a merged event.
    assert np.isneginf(frame["fused"]).all()
    np.testing.assert_allclose(frame["merged"], np.log1p(-MODEL.p_merged))


def _merged_link(model, occupancy_s, dt_s, speed_mps=25.0, **split):
    """A 15 m hop at 25 m/s (0.6 s) from a vehicle of occupancy 0.3 s to a target."""
    n = np.size(dt_s)
    return costs.link_loglik(
        model,
        dt_s=np.asarray(dt_s, dtype=float),
        mean_s=np.full(n, 0.6),
        var_s2=np.full(n, 0.002),
        source_lane_prob=np.tile([1.0, 0.0], (n, 1)),
        line=np.zeros(n, dtype=int),
        side=np.ones(n, dtype=int),
        dx_m=np.full(n, 15.0),
        n_missed=np.zeros(n),
        occupancy_s=np.asarray(occupancy_s, dtype=float),
        predicted_log_occupancy=np.full(n, np.log(0.3)),
        log_strength=np.full(n, 8.0),
        predicted_log_strength=np.full(n, 8.0),
        same_line=np.ones(n, dtype=bool),
        speed_mps=np.full(n, speed_mps),
        **split,
    )


def test_the_search_window_holds_a_time_term_its_three_parts_lift_over_the_level():
    # Each of the Gaussian, the clock outlier and the stop part is below the level less
    # log 2 here, yet their sum is above the level: each part must be bounded at less log 3.
    dx, mean, var, level = 60.0, 3.3039, 0.00142, -3.834
    dt = 3.4927
    term = costs.time_loglik(MODEL, np.array([dt]), np.array([mean]), np.array([var]), 2, dx)
    assert term[0] > level
    half = costs.time_window(MODEL, np.array([var]), np.array([level]))[0]
    lo, hi = costs.broad_travel_window_above(MODEL, dx, np.array([mean]), np.array([level]))
    assert min(mean - half, lo[0]) <= dt <= max(mean + half, hi[0])


def test_a_second_travel_prediction_mixes_into_the_time_term():
    dt = np.array([0.6, 3.0, 3.0])
    alternative = (np.full(3, 3.0), np.full(3, 0.04), np.array([np.log(0.2)] * 2 + [-np.inf]))
    plain = _merged_link(MODEL, 0.3, dt)
    mixed = _merged_link(MODEL, 0.3, dt, alternative=alternative)
    first = costs.time_loglik(MODEL, dt, np.full(3, 0.6), np.full(3, 0.002), dx_m=np.full(3, 15.0))
    other = costs.time_loglik(MODEL, dt, alternative[0], alternative[1], dx_m=np.full(3, 15.0))
    expected = np.log(0.8 * np.exp(first) + 0.2 * np.exp(other))
    np.testing.assert_allclose(mixed["time"][:2], expected[:2])
    # A link at the second prediction's time becomes likely; none without a weight changes.
    assert mixed["total"].iloc[1] > plain["total"].iloc[1] + 5.0
    assert mixed["time"].iloc[2] == plain["time"].iloc[2]


def test_a_merged_target_is_read_by_its_end():
    # Began 0.4 s early by another vehicle's field, ended where this vehicle's event ends.
    merged = _merged_link(MODEL, [0.7, 0.7], [0.2, 0.6])
    direct = _merged_link(costs.LinkModel(p_merged=0.0), [0.7, 0.7], [0.2, 0.6])
    assert merged["total"].iloc[0] > direct["total"].iloc[0] + 5.0
    # Read by its end, a long report at the right start time has its end too late.
    assert merged["total"].iloc[1] == pytest.approx(direct["total"].iloc[1], abs=0.05)
    # The end reading costs log p_merged: less than a plain detection at the right time.
    plain = _merged_link(MODEL, [0.3], [0.6])
    assert plain["total"].iloc[0] > merged["total"].iloc[0] - np.log(MODEL.p_merged) - 3.0
    assert plain["total"].iloc[0] > merged["total"].iloc[0]
    slow = _merged_link(MODEL, [0.7], [0.2], speed_mps=5.0)
    assert slow["merged"].iloc[0] == pytest.approx(np.log1p(-MODEL.p_merged))


def test_a_fused_reading_counts_where_a_satellite_explains_the_start():
    link = _merged_link(MODEL, [0.7], [0.2])
    score = (link["total"] + MODEL.log_false_density).to_numpy()
    fused = link["fused"].to_numpy()
    # Nothing else explains the target: the null is false events alone, nothing to fuse.
    alone = costs.with_fused(MODEL, score, fused, np.array([MODEL.log_false_density]))
    np.testing.assert_allclose(alone, link["total"])
    # A far-line reading of a heavy vehicle explains it 1e5 times better than a false event:
    # the direct and merged readings pay for that, the fused one does not.
    null = np.array([MODEL.log_false_density + np.log1p(1e5)])
    satellite = costs.satellite_log_density(MODEL, null)
    assert satellite[0] == pytest.approx(MODEL.log_false_density + np.log(1e5))
    mixed = costs.with_fused(MODEL, score, fused, null)
    assert mixed[0] > score[0] - null[0] + 5.0
    assert mixed[0] == pytest.approx(np.logaddexp(score, fused + satellite)[0] - null[0])
    assert np.isneginf(costs.satellite_log_density(MODEL, np.array([MODEL.log_false_density])))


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


@pytest.mark.parametrize("n_lanes", [1, 2, 3])
def test_lane_transition_keeps_probability_and_moves_to_neighbours(n_lanes):
    prob = np.eye(n_lanes)
    moved = costs.lane_transition(MODEL, prob, np.full(n_lanes, 1000.0))
    np.testing.assert_allclose(moved.sum(axis=1), 1.0)
    q = costs.lane_change_probability(MODEL, 1000.0)
    np.testing.assert_allclose(np.diag(moved), 1.0 - q if n_lanes > 1 else 1.0)
    if n_lanes == 3:
        np.testing.assert_allclose(moved[1], [q / 2, 1 - q, q / 2])
        np.testing.assert_allclose(moved[0], [1 - q, q, 0.0])


def test_lane_posterior_follows_the_side_reading():
    # A vehicle unsure of its lane, seen by the centre line of two lanes.
    prior = np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])
    post = costs.lane_posterior(
        MODEL, prior, np.array([1, 1, 1]), np.array([1, -1, 0]), np.zeros(3)
    )
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert post[0, 1] > 0.9  # side +1 on line 1: lane 1
    assert post[1, 0] > 0.9  # side -1 on line 1: lane 0
    np.testing.assert_allclose(post[2], [0.5, 0.5])  # side unknown: no evidence
    # The lane the score picks is the posterior's mode.
    _, best = costs.lane_loglik(MODEL, prior[:2], np.array([1, 1]), np.array([1, -1]), np.zeros(2))
    assert list(best) == [1, 0]


def test_infinite_predicted_variance_carries_no_signature_evidence():
    occ = costs.occupancy_loglik(MODEL, np.array([0.3, 0.3]), np.log([0.3, 3.0]), np.inf)
    strength = costs.strength_loglik(
        MODEL, np.log([3000.0, 3000.0]), np.log([3000.0, 30.0]), np.array([True, False]), np.inf
    )
    np.testing.assert_array_equal(occ, 0.0)
    np.testing.assert_array_equal(strength, 0.0)
    # A finite prediction still rewards a match and punishes a clash.
    occ = costs.occupancy_loglik(MODEL, np.array([0.3, 0.3]), np.log([0.3, 3.0]), 0.0)
    assert occ[0] > 0 > occ[1]


def test_time_term_counts_the_timing_noise_of_the_given_detections():
    gaussian = replace(MODEL, p_time_outlier=0.0, p_travel_broad=0.0)
    one = costs.time_loglik(gaussian, 0.0, 0.0, 0.0, n_timing=1)
    two = costs.time_loglik(gaussian, 0.0, 0.0, 0.0)
    sigma = MODEL.sigma_time_s
    assert one == pytest.approx(-0.5 * np.log(2 * np.pi * sigma**2))
    assert two == pytest.approx(-0.5 * np.log(2 * np.pi * 2 * sigma**2))


def test_outliers_bound_the_penalty_of_a_far_detection():
    far = np.array([0.0, 0.1, 0.3])  # s, against a prediction of 0 +- 35 ms
    robust = costs.time_loglik(MODEL, far, 0.0, 0.0)
    gaussian = costs.time_loglik(
        replace(MODEL, p_time_outlier=0.0, p_travel_broad=0.0), far, 0.0, 0.0
    )
    # At the prediction only the core's weight (1 - p_time_outlier - p_travel_broad) differs.
    assert robust[0] == pytest.approx(gaussian[0], abs=0.07)
    assert gaussian[2] < -30 and robust[2] > -8
    assert np.all(np.diff(robust) < 0)
    # Signature terms: never below log p_signature_outlier.
    clash = costs.strength_loglik(MODEL, np.log([30.0]), np.log([3000.0]), np.array([True]))
    assert clash[0] == pytest.approx(np.log(MODEL.p_signature_outlier), abs=1e-3)


def test_fit_on_truth_recovers_the_generating_fault_rates():
    case = make_case(
        n_lanes=2,
        n_cross_sections=60,
        vehicles_per_lane=150,
        p_miss=0.04,
        false_per_sensor_h=20.0,
        p_side_error=0.06,
        sigma_time_s=0.02,
        seed=3,
    )
    geo = layout.Layout.from_frame(case.sensors)
    feats = features.detection_features(case.detections, geo)
    fitted = costs.fit_link_model(feats, geo, case.vehicle)
    assert fitted.p_miss == pytest.approx(0.04, rel=0.15)
    assert fitted.false_per_sensor_h == pytest.approx(20.0, rel=0.15)
    assert fitted.p_side_error == pytest.approx(0.06, rel=0.15)
    assert fitted.sigma_time_s == pytest.approx(0.02, rel=0.1)
    # Per-event strength noise of 10 % (log-normal) on each detection of a vehicle.
    assert fitted.sigma_log_strength_same == pytest.approx(0.1, rel=0.15)
    # Fitting on nothing keeps the base model.
    assert costs.fit_link_model(feats.iloc[:0], geo, case.vehicle[:0]) == MODEL


def test_fit_on_simulated_truth_recovers_the_simulators_rates():
    simulate = pytest.importorskip("flowtrack.simulate", reason="needs the simulator (issue 3)")
    sim = simulate.simulate(scenario="free", duration_s=600.0, seed=5)
    cfg = sim.config.sensing
    geo = layout.Layout.from_frame(sim.sensors)
    feats = features.detection_features(sim.detections, geo)
    truth = sim.truth.detections.set_index("det_id").loc[sim.detections["det_id"]]
    fitted = costs.fit_link_model(feats, geo, truth["vehicle_id"].to_numpy())
    # False events: the configured Poisson rate.
    assert fitted.false_per_sensor_h == pytest.approx(cfg.false_rate_per_h, rel=0.5)
    # Misses: the sensor's own misses plus lost report batches plus merged events.
    assert cfg.miss_rate + cfg.batch_loss_rate <= fitted.p_miss <= cfg.miss_rate + 0.04
    # Timing: NTP offsets and the sampling period's quantisation, both detections apart.
    expected = np.hypot(cfg.clock_sd_s, cfg.sample_period_s / np.sqrt(12))
    assert fitted.sigma_time_s == pytest.approx(expected, rel=0.25)
    # Side errors at least the configured rate (straddling during lane changes adds some).
    assert cfg.side_error_rate <= fitted.p_side_error <= 3 * cfg.side_error_rate
    # Lane changes: as many as the truth trajectories hold.
    traj = sim.truth.trajectories.sort_values(["vehicle_id", "t"])
    same = traj["vehicle_id"].eq(traj["vehicle_id"].shift())
    changes = (traj["lane"].diff().ne(0) & same).sum()
    inside = traj["x_m"].clip(0.0, geo.x_m.max())
    km = inside.groupby(traj["vehicle_id"]).agg(lambda s: s.max() - s.min()).sum() / 1000.0
    assert fitted.lane_changes_per_km == pytest.approx(changes / km, rel=0.4)
    # Far-lane sightings: cars hardly ever, stronger vehicles far more often.
    assert fitted.p_far_line < 0.02 and fitted.far_line_strength_slope > 1.0


def test_a_split_first_part_is_scored_by_the_whole_event():
    def occupancy(**split):
        return _merged_link(MODEL, [0.2], [0.6], **split)["occupancy"].iloc[0]

    # The vehicle's occupancy is 0.3 s; a first part of 0.2 s whose event runs 0.3 s.
    own = occupancy()
    whole = occupancy(split_occupancy_s=np.array([0.3]), split_log_weight=np.log([0.5]))
    assert whole > own + 1.0
    # A whole event that fits no better costs the own reading at most half its weight.
    wrong = occupancy(split_occupancy_s=np.array([1.5]), split_log_weight=np.log([0.5]))
    assert own - np.log(2.0) - 1e-9 <= wrong < own
