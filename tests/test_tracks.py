"""Labels → result tables: numbering, smoothing, lanes, false detections."""

import numpy as np
import pandas as pd
import pytest

from flowtrack import features, io, layout, tracks


def _two_lane_case(stagger_m: float = 0.0):
    """Two vehicles at 20 and 10 m/s, lane 0 and lane 1, over 6 cross-sections, plus one
    false detection; sensors every 15 m on three lines."""
    xs = np.arange(6) * 15.0
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"L{j}_{i}" for j in range(3) for i in range(6)],
            "x_m": np.concatenate([xs, xs + stagger_m, xs]),
            "y_m": np.repeat([0.0, 3.5, 7.0], 6),
        }
    )
    rows = []
    for vehicle, (lane, v, t0) in enumerate([(0, 20.0, 1.0), (1, 10.0, 0.0)]):
        for line, side in ((lane, 1), (lane + 1, -1)):
            for i in range(6):
                x = xs[i] + (stagger_m if line == 1 else 0.0)
                t_on = t0 + (x - 0.5) / v
                rows.append((f"L{line}_{i}", t_on, t_on + 6.5 / v, 300.0, side, vehicle))
    rows.append(("L0_3", 50.0, 50.3, 80.0, 1, -1))
    det = pd.DataFrame(rows, columns=["sensor_id", "t_on", "t_off", "strength_nT", "side", "label"])
    det = det.sample(frac=1.0, random_state=0).reset_index(drop=True)
    det.insert(0, "det_id", [f"d{i}" for i in range(len(det))])
    return sensors, det


@pytest.mark.parametrize("stagger", [0.0, 7.5])
def test_build_result_numbers_smooths_and_reads_lanes(stagger):
    sensors, det = _two_lane_case(stagger)
    geo = layout.Layout.from_frame(sensors)
    feats = features.detection_features(det, geo)
    labels = det["label"].to_numpy() * 7 + 3  # arbitrary solver labels
    labels[det["label"].to_numpy() < 0] = -1
    result = tracks.build_result(det, feats, labels, geo.n_lanes)

    # Lane-1 vehicle starts first (t0 = 0 s), so it is T000001.
    assert list(result.tracks["track_id"]) == ["T000001", "T000002"]
    by_vehicle = dict(zip(det["det_id"], det["label"], strict=True))
    assign = result.assignments
    assert len(assign) == len(det)
    assert set(assign.loc[assign["det_id"].map(by_vehicle) == 1, "track_id"]) == {"T000001"}
    assert set(assign.loc[assign["det_id"].map(by_vehicle) == 0, "track_id"]) == {"T000002"}
    assert set(assign.loc[assign["det_id"].map(by_vehicle) == -1, "track_id"]) == {""}

    t = result.tracks.set_index("track_id")
    assert t.loc["T000001", "n_detections"] == 12
    assert t.loc["T000001", "mean_speed_mps"] == pytest.approx(10.0, rel=0.02)
    assert t.loc["T000002", "mean_speed_mps"] == pytest.approx(20.0, rel=0.02)
    assert (t["lane_changes"] == 0).all()

    traj = result.trajectories
    assert list(traj.columns) == ["track_id", "t", "x_m", "lane", "speed_mps"]
    lanes = traj.groupby("track_id")["lane"].unique()
    assert list(lanes["T000001"]) == [1] and list(lanes["T000002"]) == [0]
    slow = traj[traj["track_id"] == "T000001"]
    np.testing.assert_allclose(slow["speed_mps"], 10.0, rtol=0.02)
    # Front bumper 0.5 m before the sensor at t_on: x = v (t - t0) exactly on this data.
    np.testing.assert_allclose(slow["x_m"], 10.0 * slow["t"], atol=0.3)
    assert (slow["t"].diff().dropna() >= 0).all()


def test_satellites_outside_their_chain_take_their_own_tracks_state():
    sensors, det = _two_lane_case()
    geo = layout.Layout.from_frame(sensors)
    feats = features.detection_features(det, geo)
    labels = det["label"].to_numpy()
    # The fast vehicle's first cross-section and the slow one's last become satellites: one
    # before its chain starts, one after it ends, each next to the other track's rows.
    fast, slow = labels == 0, labels == 1
    satellite = (fast & (feats["t_on"] == feats["t_on"][fast].min())) | (
        slow & (feats["t_on"] == feats["t_on"][slow].max())
    )
    assert satellite.sum() == 4
    result = tracks.build_result(det, feats, labels, geo.n_lanes, satellite=satellite.to_numpy())
    traj = result.trajectories.sort_values(["track_id", "t"])
    # Each satellite gets its chain's nearest state: no jump along either track.
    assert (traj.groupby("track_id")["x_m"].diff().dropna() >= 0).all()
    assert traj.groupby("track_id")["lane"].nunique().tolist() == [1, 1]


def test_labels_are_renumbered_canonically():
    sensors, det = _two_lane_case()
    geo = layout.Layout.from_frame(sensors)
    feats = features.detection_features(det, geo)
    a = det["label"].to_numpy()
    b = np.where(a >= 0, 100 - a, -5)
    ra = tracks.build_result(det, feats, a, geo.n_lanes)
    rb = tracks.build_result(det, feats, b, geo.n_lanes)
    pd.testing.assert_frame_equal(ra.assignments, rb.assignments)
    pd.testing.assert_frame_equal(ra.tracks, rb.tracks)


def test_everything_false_gives_empty_tables():
    sensors, det = _two_lane_case()
    geo = layout.Layout.from_frame(sensors)
    feats = features.detection_features(det, geo)
    result = tracks.build_result(det, feats, np.full(len(det), -1), geo.n_lanes)
    assert (result.assignments["track_id"] == "").all()
    assert result.tracks.empty and result.trajectories.empty
    assert list(result.tracks.columns) == list(io.RESULT_COLUMNS["tracks"])
    assert tracks.summarise(result)["vehicles"] == 0


def test_lane_change_is_counted():
    xs = np.arange(10) * 15.0
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"L{j}_{i}" for j in range(3) for i in range(10)],
            "x_m": np.tile(xs, 3),
            "y_m": np.repeat([0.0, 3.5, 7.0], 10),
        }
    )
    rows = []
    for i, x in enumerate(xs):
        lane = 0 if i < 5 else 1
        t = x / 20.0
        rows.append((f"L{lane}_{i}", t, t + 0.3, 300.0, 1))
        rows.append((f"L{lane + 1}_{i}", t + 0.01, t + 0.31, 300.0, -1))
    det = pd.DataFrame(rows, columns=["sensor_id", "t_on", "t_off", "strength_nT", "side"])
    det.insert(0, "det_id", [f"d{i}" for i in range(len(det))])
    geo = layout.Layout.from_frame(sensors)
    result = tracks.build_result(
        det, features.detection_features(det, geo), np.zeros(len(det), dtype=int), geo.n_lanes
    )
    assert result.tracks["lane_changes"].tolist() == [1]
    assert tracks.summarise(result)["vehicles_per_lane"] in ({0: 1}, {1: 1})


def test_length_buckets_pad_few_short_tracks_but_not_many():
    long_ = [200] * 50
    few_short = tracks._length_buckets(np.array([*long_, 10]))
    assert np.unique(few_short).size == 1  # one short track is padded with the long ones
    many_short = tracks._length_buckets(np.array([*long_, *[10] * 500]))
    assert many_short[0] != many_short[-1]  # 500 short tracks get their own batch
    assert tracks._length_buckets(np.array([0, 5]))[1] == tracks._length_buckets(np.array([5]))[0]


def test_track_states_do_not_depend_on_which_tracks_are_filtered_together():
    sensors, det = _two_lane_case()
    lay = layout.Layout.from_frame(sensors)
    f = features.detection_features(det, lay)
    number = det["label"].to_numpy()
    prior = np.full(len(f), 15.0)
    x, P = tracks.track_states(f, number, prior)
    for v in (0, 1):
        alone = np.where(number == v, v, -1)
        xa, Pa = tracks.track_states(f, alone, prior)
        assert np.array_equal(xa[number == v], x[number == v])
        assert np.array_equal(Pa[number == v], P[number == v])
