"""The one-hop KM baseline: perfect on fault-free roads, robust to faults, empty and dead
sensors, exact matching, scikit-learn conventions."""

import itertools

import numpy as np
import pandas as pd
import pytest
from roadcase import make_case
from scipy.optimize import linear_sum_assignment

from flowtrack import io
from flowtrack.km import KMTracker, _max_weight_matching, default_q


def _partition_errors(labels: np.ndarray, vehicle: np.ndarray) -> dict:
    """Counts of everything that keeps ``labels`` from being ``vehicle`` up to renaming."""
    frame = pd.DataFrame({"label": labels, "vehicle": vehicle})
    real = frame[frame["vehicle"] >= 0]
    tracked = frame[frame["label"] >= 0]
    return {
        "split_vehicles": int((real.groupby("vehicle")["label"].nunique() > 1).sum()),
        "mixed_tracks": int((tracked.groupby("label")["vehicle"].nunique() > 1).sum()),
        "real_called_false": int((real["label"] < 0).sum()),
        "false_in_tracks": int(((frame["vehicle"] < 0) & (frame["label"] >= 0)).sum()),
    }


FAULTY = {
    "n_lanes": 2,
    "vehicles_per_lane": 60,
    "p_miss": 0.05,
    "p_side_error": 0.05,
    "sigma_time_s": 0.02,
    "seed": 4,
}
"""Two lanes with misses, wrong sides and timing noise near the published figures."""

PERFECT = {"split_vehicles": 0, "mixed_tracks": 0, "real_called_false": 0, "false_in_tracks": 0}


@pytest.mark.parametrize("motion", ["cv", "ca"])
@pytest.mark.parametrize("stagger_m", [0.0, 7.5])
def test_fault_free_single_lane_is_perfect(motion, stagger_m):
    case = make_case(n_lanes=1, stagger_m=stagger_m, vehicles_per_lane=60, seed=1)
    tracker = KMTracker(motion=motion).fit(case.detections, case.sensors)
    assert _partition_errors(tracker.labels_, case.vehicle) == PERFECT
    # The written result says the same: one track per vehicle, every detection in it.
    assign = tracker.assignments_.assign(vehicle=case.vehicle)
    assert assign.groupby("vehicle")["track_id"].nunique().eq(1).all()
    assert assign["track_id"].nunique() == len(np.unique(case.vehicle))
    assert len(tracker.tracks_) == len(np.unique(case.vehicle))
    assert not tracker.prefiltered_.any()


@pytest.mark.parametrize("stagger_m", [0.0, 5.0])
def test_fault_free_two_lanes_is_perfect(stagger_m):
    case = make_case(n_lanes=2, stagger_m=stagger_m, vehicles_per_lane=60, seed=2)
    tracker = KMTracker().fit(case.detections, case.sensors)
    assert _partition_errors(tracker.labels_, case.vehicle) == PERFECT
    lanes = tracker.trajectories_.groupby("track_id")["lane"].nunique()
    assert (lanes == 1).all()


def _whole_share(labels, vehicle) -> float:
    """Share of vehicles one track holds >= 95 % of, with nothing else in that track."""
    frame = pd.DataFrame({"label": labels, "vehicle": vehicle})
    real = frame[frame["vehicle"] >= 0]
    share = real.groupby("vehicle")["label"].agg(lambda s: s.value_counts(normalize=True).iloc[0])
    main = real.groupby("vehicle")["label"].agg(lambda s: s.mode().iloc[0])
    pure = frame[frame["label"].isin(main)].groupby("label")["vehicle"].nunique() == 1
    whole = (share >= 0.95) & main.map(pure).fillna(False).astype(bool) & (main >= 0)
    return float(whole.mean())


def test_with_faults_nearly_every_vehicle_is_whole():
    case = make_case(**FAULTY, false_per_sensor_h=2.0)
    labels = KMTracker().fit(case.detections, case.sensors).labels_
    assert _whole_share(labels, case.vehicle) >= 0.97
    assert (labels[case.vehicle < 0] < 0).mean() >= 0.8


def test_refit_learns_a_false_rate_far_from_the_default():
    # 10 false events per sensor-hour, ten times the default model's.
    case = make_case(**FAULTY, false_per_sensor_h=10.0)
    false = case.vehicle < 0
    once = KMTracker().fit(case.detections, case.sensors)
    twice = KMTracker(refit=1).fit(case.detections, case.sensors)
    assert twice.model_.false_per_sensor_h == pytest.approx(10.0, rel=0.3)
    kept_out = (twice.labels_[false] < 0).mean()
    assert kept_out >= 0.9
    assert kept_out > (once.labels_[false] < 0).mean()
    assert _whole_share(twice.labels_, case.vehicle) >= 0.97


def _in_main_track(labels, vehicle) -> float:
    """Share of the real detections that are in their vehicle's most common track."""
    real = vehicle >= 0
    main = pd.Series(labels[real]).groupby(vehicle[real]).agg(lambda s: s.mode().iloc[0])
    return float((labels[real] == main.reindex(vehicle[real]).to_numpy()).mean())


def test_split_events_mostly_join_their_vehicle():
    # A fifth of the vehicles are 12 m long; 30 % of their events are split in two.
    case = make_case(n_lanes=2, vehicles_per_lane=40, p_split=0.3, seed=12)
    whole = make_case(n_lanes=2, vehicles_per_lane=40, seed=12)
    assert len(case.detections) - len(whole.detections) > 50
    joined = KMTracker().fit(case.detections, case.sensors).labels_
    apart = KMTracker(split_gap_m=None).fit(case.detections, case.sensors).labels_
    assert _in_main_track(joined, case.vehicle) >= 0.985
    assert _in_main_track(joined, case.vehicle) > _in_main_track(apart, case.vehicle) + 0.02
    # A break is cheap for KM (km.KM_P_BREAK): a lone detection between two may go false.
    assert (joined[case.vehicle >= 0] < 0).mean() <= 1e-3


def test_cv_and_ca_both_run_and_differ_only_in_the_motion_model():
    case = make_case(n_lanes=1, vehicles_per_lane=20, sigma_time_s=0.02, seed=5)
    cv = KMTracker(motion="cv").fit(case.detections, case.sensors)
    ca = KMTracker(motion="ca").fit(case.detections, case.sensors)
    assert _partition_errors(cv.labels_, case.vehicle) == PERFECT
    assert _partition_errors(ca.labels_, case.vehicle) == PERFECT
    assert default_q("cv") == pytest.approx(2.08, abs=0.01)
    assert default_q("ca") == pytest.approx(1.79, abs=0.01)


def test_empty_input_gives_empty_contract_tables():
    case = make_case(n_lanes=1, vehicles_per_lane=2)
    empty = case.detections.iloc[:0]
    tracker = KMTracker().fit(empty, case.sensors)
    assert tracker.labels_.size == 0
    for name, columns in io.RESULT_COLUMNS.items():
        table = getattr(tracker.result_, name)
        assert table.empty
        assert list(table.columns)[: len(columns)] == list(columns)


def test_a_dead_sensor_is_not_an_error_and_costs_nothing():
    case = make_case(n_lanes=2, vehicles_per_lane=30, seed=6)
    dead = case.detections["sensor_id"].isin(["L1-010", "L0-011", "L2-020"]).to_numpy()
    tracker = KMTracker().fit(case.detections[~dead].reset_index(drop=True), case.sensors)
    assert _partition_errors(tracker.labels_, case.vehicle[~dead]) == PERFECT


def test_isolated_false_detection_is_dropped_before_association():
    case = make_case(n_lanes=1, vehicles_per_lane=5, seed=7)
    t_end = case.detections["t_on"].max()
    extra = pd.DataFrame(
        {
            "det_id": ["false-1"],
            "sensor_id": ["L0-015"],
            "t_on": [t_end + 30.0],
            "t_off": [t_end + 30.4],
            "strength_nT": [400.0],
            "side": np.array([1], dtype=np.int8),
        }
    )
    detections = pd.concat([case.detections, extra], ignore_index=True)
    tracker = KMTracker().fit(detections, case.sensors)
    assert tracker.prefiltered_.tolist() == [False] * len(case.detections) + [True]
    assert tracker.labels_[-1] == -1
    assert tracker.assignments_["track_id"].iloc[-1] == ""
    # Without the pre-processing it still ends as a one-detection vehicle, declared false.
    assert KMTracker(prefilter=False).fit(detections, case.sensors).labels_[-1] == -1


def test_fit_is_deterministic_and_follows_scikit_learn_conventions():
    case = make_case(n_lanes=2, vehicles_per_lane=20, p_miss=0.05, sigma_time_s=0.02, seed=8)
    tracker = KMTracker(motion="ca", max_misses=4)
    assert not any(name.endswith("_") for name in vars(tracker))
    assert tracker.get_params()["max_misses"] == 4
    assert tracker.fit(case.detections, case.sensors) is tracker
    again = KMTracker(motion="ca", max_misses=4).fit(case.detections, case.sensors)
    np.testing.assert_array_equal(tracker.labels_, again.labels_)
    assert set(tracker.timings_) == {
        "features",
        "prefilter",
        "associate",
        "result",
        "total",
        "build",
        "solve",
    }
    t = tracker.timings_
    assert t["build"] == t["features"] + t["prefilter"] and t["solve"] == t["associate"]
    tracker.set_params(p_miss=0.1, gate_sigmas=3.0)
    assert tracker.model.p_miss == 0.1 and tracker.gate_sigmas == 3.0
    with pytest.raises(ValueError, match="no parameter"):
        tracker.set_params(speed=1)
    with pytest.raises(ValueError, match="motion"):
        KMTracker(motion="cvx").fit(case.detections, case.sensors)


def test_refit_estimates_the_model_from_the_first_pass():
    case = make_case(n_lanes=2, vehicles_per_lane=40, p_miss=0.03, sigma_time_s=0.015, seed=9)
    tracker = KMTracker(refit=1).fit(case.detections, case.sensors)
    assert tracker.model_ != tracker.model
    assert tracker.model_.sigma_time_s == pytest.approx(0.015, rel=0.25)
    assert _partition_errors(tracker.labels_, case.vehicle)["split_vehicles"] <= 1


def _brute_force_best(rows, cols, gain):
    """Best total gain over every matching of a tiny graph (positive-gain edges only)."""
    best = 0.0
    edges = [i for i in range(gain.size) if gain[i] > 0]
    for k in range(1, len(edges) + 1):
        for subset in itertools.combinations(edges, k):
            r = [rows[i] for i in subset]
            c = [cols[i] for i in subset]
            if len(set(r)) == k and len(set(c)) == k:
                best = max(best, float(sum(gain[i] for i in subset)))
    return best


@pytest.mark.parametrize("seed", range(20))
def test_matching_is_an_optimal_matching(seed):
    rng = np.random.default_rng(seed)
    n_r, n_c = rng.integers(1, 6, 2)
    pairs = [(r, c) for r in range(n_r) for c in range(n_c) if rng.random() < 0.5]
    if not pairs:
        return
    rows, cols = (np.array(a) for a in zip(*pairs, strict=True))
    gain = rng.normal(1.0, 2.0, rows.size)
    take = _max_weight_matching(rows, cols, gain)
    assert len(set(rows[take])) == take.sum() == len(set(cols[take]))
    assert (gain[take] > 0).all()
    assert gain[take].sum() == pytest.approx(_brute_force_best(rows, cols, gain))


def test_matching_on_a_large_sparse_graph_equals_dense_assignment():
    rng = np.random.default_rng(0)
    n = 300
    rows = np.repeat(np.arange(n), 4)
    cols = np.clip(rows + rng.integers(-3, 4, rows.size), 0, n - 1)
    keys = np.unique(rows * n + cols)
    rows, cols = keys // n, keys % n
    gain = rng.exponential(1.0, rows.size)
    take = _max_weight_matching(rows, cols, gain)
    dense = np.zeros((n, n))
    dense[rows, cols] = gain
    r, c = linear_sum_assignment(dense, maximize=True)
    assert gain[take].sum() == pytest.approx(dense[r, c].sum())
