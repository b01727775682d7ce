"""The global tracker end to end on small synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_scene

from flowtrack.costs import LinkModel, travel_time_bounds
from flowtrack.features import detection_features
from flowtrack.flow import FlowTracker, Rows, solve_passes
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor
from flowtrack.simulate import simulate


def _purity(labels: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(share of tracked detections whose track's majority vehicle is theirs, vehicles split)."""
    tracked = labels >= 0
    agree, splits = 0, 0
    for track in np.unique(labels[tracked]):
        vehicles = truth[labels == track]
        agree += np.max(np.bincount(vehicles[vehicles >= 0] + 1, minlength=1), initial=0)
    for v in np.unique(truth[truth >= 0]):
        splits += np.unique(labels[truth == v]).size - 1
    return agree / max(tracked.sum(), 1), splits


def test_fault_free_scene_is_tracked_perfectly():
    sensors, detections, truth = make_scene(
        5,
        n_vehicles=30,
        p_miss=0.0,
        n_false=0,
        p_side_error=0.0,
        timing_sd_s=0.005,
        lane_change_fraction=0.0,
    )
    labels = FlowTracker().fit(detections, sensors).labels_
    assert (labels >= 0).all()
    # One track per vehicle, one vehicle per track.
    pairs = np.unique(np.stack([labels, truth]), axis=1)
    assert pairs.shape[1] == np.unique(truth).size == np.unique(labels).size


# The toy scene has no car-following: slow vehicles keep nearly equal speeds and lanes so
# that none drives through another.
SLOW = {"headway_s": 3.0, "speed_mps": 4.0, "speed_spread": 0.02, "lane_change_fraction": 0}


@pytest.mark.parametrize("kw", [{}, {"stagger_m": 7.5}, SLOW])
def test_scene_with_faults_is_tracked_well(kw):
    sensors, detections, truth = make_scene(6, n_vehicles=40, n_false=12, **kw)
    tracker = FlowTracker(max_skip=2).fit(detections, sensors)
    chain = tracker.chain_labels_  # the flow's chains, before satellites are attached
    purity, splits = _purity(chain, truth)
    # The slow scene's vehicles keep exactly the same speed, which the link model (speeds
    # spread by 1.5 m/s around the local prior) does not expect: a few one-section swaps.
    assert purity > 0.98 and splits <= 5
    # Most false events are left out.
    assert (chain[truth < 0] < 0).mean() >= 0.6
    assert np.unique(chain[chain >= 0]).size == tracker.solution_.n_tracks
    assert tracker.build_time_s_ > 0 and tracker.solve_time_s_ > 0


def test_tracks_move_forward_in_space_and_time(scene):
    sensors, layout, detections, _ = scene
    tracker = FlowTracker().fit(detections, sensors)
    f = detection_features(detections, layout)
    rank = np.lexsort((layout.line, layout.x_m)).argsort()[f["sensor"].to_numpy()]
    slack = -travel_time_bounds(LinkModel(), 0.0)[0]  # timing noise on a zero-length hop
    for track in np.unique(tracker.chain_labels_[tracker.chain_labels_ >= 0]):
        rows = np.flatnonzero(tracker.chain_labels_ == track)
        rows = rows[np.argsort(rank[rows], kind="stable")]
        assert np.all(np.diff(rank[rows]) > 0)  # never the same sensor twice, never backwards
        assert np.all(np.diff(f["t_on"].to_numpy()[rows]) >= -slack)


def test_deterministic_across_runs_and_solvers(scene):
    sensors, _, detections, _ = scene
    runs = [FlowTracker(solver=s).fit(detections, sensors) for s in ("ortools", "ortools", "highs")]
    assert all(np.array_equal(r.labels_, runs[0].labels_) for r in runs)
    assert runs[0].objective_ == runs[2].objective_


def test_empty_detections():
    sensors, detections, _ = make_scene(0)
    tracker = FlowTracker().fit(detections.iloc[:0], Layout.from_frame(sensors))
    assert tracker.labels_.shape == (0,) and tracker.n_tracks_ == 0


def test_unknown_sensor_is_an_error():
    sensors, detections, _ = make_scene(0)
    detections.loc[3, "sensor_id"] = "nowhere"
    with pytest.raises(ValueError, match="nowhere"):
        FlowTracker().fit(detections, sensors)


def test_track_predictor_reuses_unchanged_tracks_exactly():
    """A predictor built with the previous pass's predictor gives the same states as one
    built from scratch, when some tracks changed and others did not."""
    from flowtrack.predictors import TrackPredictor, _same_tracks

    sensors, detections, truth = make_scene(3, n_vehicles=12)
    layout = Layout.from_frame(sensors)
    f = detection_features(detections, layout)
    old = truth.copy()
    new = truth.copy()
    # Cut one vehicle's track in two and merge two others: those tracks changed.
    v = np.flatnonzero(truth == 2)
    new[v[v.size // 2 :]] = 100
    new[truth == 5] = 4
    same = _same_tracks(old, new)
    assert not same[truth == 2].any() and not same[(truth == 4) | (truth == 5)].any()
    assert same[truth == 7].all() and not same[truth < 0].any()
    first = TrackPredictor(f, layout, LinkModel(), old)
    reused = TrackPredictor(f, layout, LinkModel(), new, previous=first)
    fresh = TrackPredictor(f, layout, LinkModel(), new)
    assert np.array_equal(reused._x, fresh._x) and np.array_equal(reused._P, fresh._P)
    assert np.array_equal(reused._lane_prob, fresh._lane_prob)
    assert np.array_equal(reused.speed_mps, fresh.speed_mps)


@pytest.mark.parametrize("speed_mps", [25.0, 5.0])
def test_a_build_that_reuses_unchanged_links_gives_the_same_graph(speed_mps):
    # At 5 m/s the followers are predicted from their leaders' tracks (at 15 m/s and below):
    # a follower of the changed track has new links though its own track is the same.
    from flowtrack.graph import build_graph, build_graph_links
    from flowtrack.predictors import TrackPredictor

    sensors, detections, truth = make_scene(3, n_vehicles=12, speed_mps=speed_mps)
    layout = Layout.from_frame(sensors)
    f = detection_features(detections, layout)
    changed = truth.copy()
    v = np.flatnonzero(truth == 2)
    changed[v[v.size // 2 :]] = 100  # one vehicle's track cut in two
    model = LinkModel(follow_speed_mps=15.0)
    first = TrackPredictor(f, layout, model, truth)
    second = TrackPredictor(f, layout, model, changed, previous=first)
    same = second.same_as_previous
    assert same.any() and not same.all() and not same[truth == 2].any()
    _, links = build_graph_links(detections, layout, predictor=first, features=f)
    fresh = build_graph(detections, layout, predictor=second, features=f)
    reused, _ = build_graph_links(
        detections, layout, predictor=second, features=f, reuse=(links, same)
    )
    for name in ("tail", "head", "capacity", "cost", "cost_int", "kind", "n_missed"):
        np.testing.assert_array_equal(getattr(reused, name), getattr(fresh, name))
    np.testing.assert_array_equal(reused.target_lane, fresh.target_lane)


def test_a_given_first_predictor_is_a_later_pass():
    # What the windows' sweeps rely on: one pass costed from a predictor made from a first
    # solution's chains is the second pass of the re-weighting.
    sim = simulate(scenario="stopgo", duration_s=120.0, road={"length_m": 300.0}, seed=2)
    layout = Layout.from_frame(sim.sensors)
    model = LinkModel()
    features = detection_features(sim.detections, layout, model.effective_length_m)
    first = solve_passes(features, layout, model, n_passes=1, finish=False)
    assert not first.satellite.any() and np.array_equal(first.labels, first.chain)
    assert (first.passes["exchanges"] == 0).all()
    two = solve_passes(features, layout, model, n_passes=2, finish=False)
    assert len(two.passes) == 2 and two.passes["changed"].iloc[1] > 0  # pass 2 did something
    predictor = TrackPredictor(features, layout, model, first.chain)
    given = solve_passes(
        features, layout, model, n_passes=1, predictor=Rows(predictor, np.arange(len(features)))
    )
    again = solve_passes(features, layout, model, n_passes=2)
    assert np.array_equal(given.labels, again.labels)
    assert np.array_equal(given.satellite, again.satellite)
