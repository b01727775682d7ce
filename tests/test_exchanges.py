"""Tail exchanges between tracks (flowtrack.exchanges) and the causal lane filter they rely on."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import make_scene

from flowtrack import satellites
from flowtrack.costs import LinkModel
from flowtrack.exchanges import exchange_tails
from flowtrack.features import detection_features
from flowtrack.flow import FlowTracker
from flowtrack.graph import DetectionPrior, detection_null_density, track_labels
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor, lane_filter
from flowtrack.solvers import check_flow

# Two vehicles side by side in the two lanes (0.1 s apart), no faults.
SIDE_BY_SIDE = {
    "n_vehicles": 2,
    "headway_s": 0.2,
    "speed_spread": 0.02,
    "p_miss": 0.0,
    "n_false": 0,
    "p_side_error": 0.0,
    "lane_change_fraction": 0.0,
}


def _swap(graph, flow, labels, section_m):
    """``flow`` with the two tracks' tails exchanged after the links into ``section_m``."""
    links = graph.links()
    used = links[flow[links] > 0]
    u = graph.node_detection(graph.tail[used])
    v = graph.node_detection(graph.head[used])
    pairs = {(a, b): e for a, b, e in zip(u, v, used, strict=True)}
    every = {
        (a, b): e
        for a, b, e in zip(
            graph.node_detection(graph.tail[links]),
            graph.node_detection(graph.head[links]),
            links,
            strict=True,
        )
    }
    for (a, b), e in pairs.items():
        for (c, d), f in pairs.items():
            if labels[a] < labels[c] and (a, d) in every and (c, b) in every:
                if np.isfinite(section_m[a]) and abs(section_m[a] - section_m[c]) < 1.0:
                    out = flow.copy()
                    out[[e, f]] = 0
                    out[[every[(a, d)], every[(c, b)]]] = 1
                    return out
    raise AssertionError("no exchange found")


def test_an_exchange_made_by_hand_is_undone():
    sensors, detections, truth = make_scene(1, **SIDE_BY_SIDE)
    layout = Layout.from_frame(sensors)
    model = LinkModel()
    tracker = FlowTracker(exchanges=False).fit(detections, layout)
    graph, flow = tracker.graph_, tracker.solution_.flow
    labels = track_labels(graph, flow)
    assert np.unique(np.stack([labels, truth]), axis=1).shape[1] == 2  # tracked exactly
    f = tracker.features_
    x = f["x_m"].to_numpy()
    middle = np.median(x)
    near = np.where(np.abs(x - middle) < 10.0, x, np.inf)
    swapped = _swap(graph, flow, labels, near)
    swapped_labels = track_labels(graph, swapped)
    assert not np.array_equal(swapped_labels, labels)
    prior = DetectionPrior(f, layout, model)
    predictor = TrackPredictor(f, layout, model, swapped_labels, speed_mps=prior.speed_mps)
    log_null = detection_null_density(model, f, layout, predictor)
    split = satellites.split_occupancy(model, f)
    args = (f, np.arange(len(f)), swapped_labels, layout, model, prior.speed_mps, log_null, split)
    repaired, made = exchange_tails(graph, swapped, *args)
    check_flow(graph, repaired)
    assert made == 1
    assert np.array_equal(track_labels(graph, repaired), labels)
    # Judged again, the repaired flow stays: no exchange raises its tracks' likelihood.
    again, made = exchange_tails(graph, repaired, f, np.arange(len(f)), labels, *args[3:])
    assert made == 0 and np.array_equal(again, repaired)
    # Below the speed from which tracks are judged again, nothing is exchanged.
    slow, made = exchange_tails(graph, swapped, *args, min_speed_mps=100.0)
    assert made == 0 and np.array_equal(slow, swapped)


def test_tracker_records_its_exchanges_and_keeps_a_valid_flow():
    sensors, detections, _ = make_scene(4, n_vehicles=30, headway_s=1.0)
    tracker = FlowTracker().fit(detections, sensors)
    check_flow(tracker.graph_, tracker.solution_.flow)
    passes = tracker.passes_
    # One row per pass after the clock pass, though each is solved on its own recalibration.
    assert len(passes) == tracker.n_passes - 1
    assert "exchanges" in passes and (passes["exchanges"].iloc[:-1] == 0).all()
    graph, flow = tracker.graph_, tracker.solution_.flow
    assert tracker.objective_ == pytest.approx(float(graph.cost @ flow))
    assert np.array_equal(track_labels(graph, flow) >= 0, tracker.chain_labels_ >= 0)
    off = FlowTracker(exchanges=False).fit(detections, sensors)
    assert (off.passes_["exchanges"] == 0).all()
    if passes["exchanges"].iloc[-1] == 0:
        assert np.array_equal(off.labels_, tracker.labels_)


def test_decided_rows_are_grouped_by_their_track():
    """A carried track's history is its own decided rows, not their positions in a list."""
    from flowtrack.exchanges import _rows_by_label

    rows = np.array([5, 7, 9, 12, 20])
    label = np.array([3, 3, 8, 8, 3])
    groups = _rows_by_label(rows, label)
    assert set(groups) == {3, 8}
    assert groups[3].tolist() == [5, 7, 20] and groups[8].tolist() == [9, 12]
    assert _rows_by_label(rows[:0], label[:0]) == {}


def _one_track(line, side, x):
    """Features of one track's detections at ``x`` (m) on ``line`` with ``side``, 1 s apart."""
    n = len(line)
    sensors = make_scene(0)[0]
    layout = Layout.from_frame(sensors)
    ids = [
        sensors["sensor_id"][(sensors["line"] == ln) & (np.isclose(sensors["x_m"], xm))].iloc[0]
        for ln, xm in zip(line, x, strict=True)
    ]
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i}" for i in range(n)],
            "sensor_id": ids,
            "t_on": np.arange(n, dtype=float),
            "t_off": np.arange(n) + 0.3,
            "strength_nT": 3000.0,
            "side": side,
        }
    )
    return detection_features(detections, layout), np.zeros(n, dtype=int)


def test_lane_filter_follows_the_readings_causally():
    model = LinkModel()
    # Lane 0: line 0 (side +1) and line 1 (side −1); then lane 1: line 1 (+1) and line 2 (−1).
    line = [0, 1, 0, 1, 1, 2, 1, 2]
    side = [1, -1, 1, -1, 1, -1, 1, -1]
    x = [0, 0, 15, 15, 30, 30, 45, 45]
    f, labels = _one_track(line, side, x)
    prob = lane_filter(model, f, labels, 2)
    assert np.allclose(prob.sum(axis=1), 1.0)
    assert (prob[:4, 0] > 0.99).all()
    # An inner-line reading of the other lane moves it less than an edge-line one.
    assert 0.5 < prob[4, 0] < 0.99
    assert prob[5, 1] > 0.9 and prob[7, 1] > 0.99
    # Causal: a detection's distribution does not depend on the ones after it.
    head, head_labels = f.iloc[:5].reset_index(drop=True), labels[:5]
    assert np.allclose(lane_filter(model, head, head_labels, 2), prob[:5])
    # Detections in no track get none.
    assert np.isnan(lane_filter(model, f, np.full(len(f), -1), 2)).all()
    # Without side errors a wrong side on an edge line is impossible in every lane: it says
    # nothing, and the distribution goes on from the one before.
    f, labels = _one_track([0, 1, 0], [1, -1, -1], [0, 0, 15])
    sure = lane_filter(LinkModel(p_side_error=0.0), f, labels, 2)
    assert np.isfinite(sure).all() and sure[2, 0] > 0.99
