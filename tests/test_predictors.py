"""Track predictions: a follower's travel times from its leader's track (Newell)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from conftest import make_scene

from flowtrack.costs import LinkModel
from flowtrack.features import detection_features
from flowtrack.flow import Rows
from flowtrack.graph import DetectionPrior, EdgeKind, build_graph_links
from flowtrack.layout import Layout
from flowtrack.predictors import (
    FOLLOW_SD_S,
    JAM_SPACING_M,
    OWN_WEIGHT,
    LeaderPaths,
    TrackPredictor,
    follow_var,
)

X = np.array([0.0, 15.0, 30.0, 45.0])


def one_lane(rows):
    """Sensors at ``X`` on the two lines of one lane; detections ``(x index, t_on)`` on
    line 0, each of a car at 5 m/s."""
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"s{line}{k}" for line in (0, 1) for k in range(X.size)],
            "x_m": np.tile(X, 2),
            "y_m": np.repeat([0.0, 3.5], X.size),
            "line": np.repeat([0, 1], X.size),
        }
    )
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i}" for i in range(len(rows))],
            "sensor_id": [f"s0{k}" for k, _ in rows],
            "t_on": [t for _, t in rows],
            "t_off": [t + 1.3 for _, t in rows],
            "strength_nT": 3000.0,
            "side": np.int8(1),
        }
    )
    layout = Layout.from_frame(sensors)
    return layout, detection_features(detections, layout)


def test_time_at_interpolates_along_each_track():
    _, f = one_lane([(0, 0.0), (1, 3.0), (2, 33.0), (0, 2.0)])
    paths = LeaderPaths(f, np.array([0, 0, 0, 1]), np.zeros(4, dtype=int))
    got = paths.time_at(np.array([0, 0, 0, 0, 0, 1, 1]), np.array([0, 7.5, 15, 22.5, 31, 0, 1]))
    np.testing.assert_allclose(got[:4], [0.0, 1.5, 3.0, 18.0])
    assert np.isnan(got[4])  # beyond the track's last detection
    assert got[5] == 2.0 and np.isnan(got[6])  # a one-detection track spans its point only


def test_the_leader_is_the_track_before_at_the_same_sensor_and_lane():
    _, f = one_lane([(0, 0.0), (0, 2.0), (0, 4.0), (1, 3.0), (0, 5.0)])
    labels = np.array([7, 8, 9, 7, 6])
    paths = LeaderPaths(f, labels, np.array([0, 1, 0, 0, 1]))
    # Lane 0 at the first sensor: 7 then 9, with 8 of lane 1 between them in time; lane 1:
    # 8 then 6. The second sensor's one detection has no one before it.
    np.testing.assert_array_equal(paths.leader, [-1, -1, 7, -1, 8])
    untracked = LeaderPaths(f, np.array([7, -1, 8, 7]), np.zeros(4, dtype=int))
    np.testing.assert_array_equal(untracked.leader, [-1, -1, 7, -1])


def test_no_tracks_no_leaders():
    _, f = one_lane([(0, 0.0), (1, 3.0)])
    paths = LeaderPaths(f, np.array([-1, -1]), np.zeros(2, dtype=int))
    np.testing.assert_array_equal(paths.leader, [-1, -1])
    assert np.isnan(paths.time_at(np.array([0]), np.array([0.0]))).all()
    assert np.isnan(paths.travel(np.array([0, 1]), np.array([15.0, 15.0]))).all()


def test_a_follower_whose_leader_left_is_predicted_again():
    # The leader's track is gone from the second labelling: the follower's own track is the
    # same, but its prediction is not, so its links must not be taken over.
    layout, f = one_lane([(0, 0.0), (1, 3.0), (2, 33.0), (3, 36.0), (0, 2.0), (1, 5.0)])
    model = LinkModel(follow_speed_mps=15.0)
    speed = np.full(len(f), 5.0)
    first = TrackPredictor(f, layout, model, np.array([0, 0, 0, 0, 1, 1]), speed_mps=speed)
    labels = np.array([-1, -1, -1, -1, 1, 1])
    second = TrackPredictor(f, layout, model, labels, speed_mps=speed, previous=first)
    rows, dx = np.array([4, 5]), np.full(2, 15.0)
    assert not np.allclose(first.travel(rows, dx)[0], second.travel(rows, dx)[0])
    assert not second.same_as_previous[rows].any()


def test_a_slow_follower_stops_where_its_leader_stopped():
    # The leader stops for 30 s between x = 15 and x = 30; the follower, 2 s behind at
    # x = 0, is predicted to take what the leader took one jam spacing further on.
    layout, f = one_lane([(0, 0.0), (1, 3.0), (2, 33.0), (3, 36.0), (0, 2.0)])
    labels = np.array([0, 0, 0, 0, 1])
    model = LinkModel(follow_speed_mps=15.0)
    speed = np.full(len(f), 5.0)
    predictor = TrackPredictor(f, layout, model, labels, speed_mps=speed)
    assert predictor.speed_mps[4] < model.follow_speed_mps
    mean, var = predictor.travel(np.array([4, 4]), np.array([15.0, 30.0]))
    t_lead = np.interp(X + JAM_SPACING_M, X, [0.0, 3.0, 33.0, 36.0])
    expected = np.array([t_lead[1] - t_lead[0], t_lead[2] - t_lead[0]])
    np.testing.assert_allclose(mean, expected)
    np.testing.assert_allclose(var, follow_var(expected))
    # Beyond the leader's last detection, and for the leader itself: the own prediction.
    own = TrackPredictor(f, layout, model, np.array([0, 0, 0, 0, -1]), speed_mps=speed)
    far = predictor.travel(np.array([4, 0]), np.array([45.0, 15.0]))
    alone = own.travel(np.array([4, 0]), np.array([45.0, 15.0]))
    np.testing.assert_allclose(far, alone)
    # Where the leader predicts, the own prediction stays as a second component; nowhere else.
    rows, dx = np.array([4, 4, 0]), np.array([15.0, 45.0, 15.0])
    _, _, (alt_mean, alt_var, log_weight) = predictor.travel_parts(rows, dx)
    mine = own.travel(rows[:1], dx[:1])
    np.testing.assert_allclose([alt_mean[0], alt_var[0]], [mine[0][0], mine[1][0]])
    np.testing.assert_array_equal(log_weight, [np.log(OWN_WEIGHT), -np.inf, -np.inf])
    alone = TrackPredictor(f, layout, model, labels, speed_mps=speed, follow=False)
    assert alone.travel_parts(rows, dx)[2] is None


@pytest.mark.parametrize("speed_mps, follow_speed_mps", [(5.0, 15.0), (25.0, 15.0), (5.0, 0.0)])
def test_followers_use_the_leader_only_in_congested_traffic(speed_mps, follow_speed_mps):
    sensors, detections, truth = make_scene(
        1, n_lanes=1, speed_mps=speed_mps, speed_spread=0.0, n_false=0, p_miss=0.0
    )
    layout = Layout.from_frame(sensors)
    f = detection_features(detections, layout)
    model = LinkModel(follow_speed_mps=follow_speed_mps)
    predictor = TrackPredictor(f, layout, model, truth)
    follows = predictor._follows(np.arange(len(f)))
    assert follows.any() == (speed_mps < follow_speed_mps)
    rows = np.flatnonzero(f["x_m"].to_numpy() < 100.0)
    mean, var = predictor.travel(rows, np.full(rows.size, 15.0))
    if follows.any():
        # Every car drives at the same speed: its leader's travel time is its own.
        lead = follows[rows]
        np.testing.assert_allclose(mean[lead], 15.0 / speed_mps, atol=0.05)
        np.testing.assert_allclose(var[lead], follow_var(mean[lead]))
    else:
        alone = TrackPredictor(f, layout, model, truth, follow=False).travel(
            rows, np.full(rows.size, 15.0)
        )
        np.testing.assert_array_equal(mean, alone[0])
        np.testing.assert_array_equal(var, alone[1])


def test_the_follow_spread_grows_faster_than_the_travel_time():
    """A leader's stop between two of its detections is interpolated over: the longer the
    hop takes, the larger its share of the error."""
    tau = np.array([0.0, 2.0, 10.0, 40.0])
    sd = np.sqrt(follow_var(tau))
    assert sd[0] == pytest.approx(FOLLOW_SD_S)
    assert np.all(np.diff(sd / np.maximum(tau, 1e-9))[1:] > 0)


def test_a_window_of_rows_passes_the_second_component_on():
    # The windows cost their links through flow.Rows: without it the mixture would be lost.
    layout, f = one_lane([(0, 0.0), (1, 3.0), (2, 33.0), (3, 36.0), (0, 2.0)])
    model = LinkModel(follow_speed_mps=15.0)
    labels = np.array([0, 0, 0, 0, 1])
    predictor = TrackPredictor(f, layout, model, labels, speed_mps=np.full(len(f), 5.0))
    dx = np.array([15.0, 15.0])
    got = Rows(predictor, np.array([4, 0])).travel_parts(np.array([0, 1]), dx)
    want = predictor.travel_parts(np.array([4, 0]), dx)
    for a, b in zip((*got[:2], *got[2]), (*want[:2], *want[2]), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(got[2][2][0]) and np.isneginf(got[2][2][1])


def test_following_faster_than_merged_readings_is_refused():
    with pytest.raises(ValueError, match="merged_min_speed_mps"):
        LinkModel(follow_speed_mps=20.0)
    assert LinkModel(follow_speed_mps=20.0, merged_min_speed_mps=20.0).follow_speed_mps == 20.0


def test_the_successor_is_the_next_detection_of_the_track_up_the_road():
    layout, f = one_lane([(1, 3.0), (0, 0.01), (0, 2.0), (2, 6.0), (1, 5.0), (3, 9.0), (0, 0.0)])
    # The last detection is on the cross-section's other line, just before the first line's:
    # the chain goes from line 0 to line 1 there all the same.
    f.loc[6, ["sensor", "line"]] = [X.size, 1]
    labels = np.array([0, 0, 1, 0, 1, -1, 0])
    predictor = TrackPredictor(f, layout, LinkModel(), labels)
    np.testing.assert_array_equal(predictor.successor(np.arange(7)), [3, 6, 4, -1, -1, -1, 0])
    # Through a window's rows: a successor outside them is none.
    window = Rows(predictor, np.array([6, 0, 1]))
    np.testing.assert_array_equal(window.successor(np.arange(3)), [1, -1, 0])
    assert Rows(DetectionPrior(f, layout, LinkModel()), np.arange(6)).successor([0]) is None
    # A labelling not kept names none; kept after it, its links are searched again.
    unkept = TrackPredictor(f, layout, LinkModel(), labels, keep=False)
    assert unkept.successor(np.arange(7)) is None
    again = TrackPredictor(f, layout, LinkModel(), labels, previous=unkept)
    twice = TrackPredictor(f, layout, LinkModel(), labels, previous=predictor)
    searched = predictor.successor(np.arange(7)) >= 0
    assert searched.any() and twice.same_as_previous[searched].any()
    np.testing.assert_array_equal(again.same_as_previous, twice.same_as_previous & ~searched)


@pytest.mark.parametrize("keep_nats", [0.5, 30.0])
def test_links_of_the_previous_tracks_gain_keep_nats(keep_nats):
    # A car at 15 m/s takes 2 s for its last 15 m: 15.7 nats too slow for its own costs.
    layout, f = one_lane([(0, 0.0), (1, 1.0), (2, 2.0), (3, 4.0)])
    labels = np.zeros(4, dtype=int)

    def links(keep):
        model = replace(LinkModel(follow_speed_mps=0.0), keep_nats=keep)
        predictor = TrackPredictor(f, layout, model, labels, speed_mps=np.full(len(f), 15.0))
        graph, _ = build_graph_links(None, layout, model, predictor=predictor, features=f)
        link = graph.kind == EdgeKind.LINK
        pairs = zip((graph.tail[link] - 3) // 2, (graph.head[link] - 2) // 2, strict=True)
        return dict(zip(pairs, graph.cost[link], strict=True))

    bare, kept = links(0.0), links(keep_nats)
    for (a, b), cost in bare.items():
        assert kept[(a, b)] == pytest.approx(cost - (keep_nats if b == a + 1 else 0.0))
    # The search reaches the pruned link once the gain can lift it over the pruning bound.
    assert (2, 3) not in bare
    assert ((2, 3) in kept) == (keep_nats == 30.0)
