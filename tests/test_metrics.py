"""Scoring: hand-made cases where every number is known, invariants, and TrackEval checks."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from conftest import make_event_case, make_result, make_truth
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from flowtrack import io, metrics

# --------------------------------------------------------------------------- detection level


def test_perfect_result():
    truth = make_truth({"A": ["a1", "a2", "a3", "a4"], "B": ["b1", "b2", "b3"]}, false=["f1"])
    result = make_result(truth, {"X": ["a1", "a2", "a3", "a4"], "Y": ["b1", "b2", "b3"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (7, 0, 0)
    assert s.idf1 == s.idp == s.idr == 1.0
    assert s.track_accuracy == 1.0
    assert (s.id_switches, s.fragmentations, s.false_tracks) == (0, 0, 0)
    assert (s.count_error, s.count_error_rel) == (0, 0.0)
    assert (s.n_truth_detections, s.n_track_detections, s.n_false_detections) == (7, 7, 1)
    assert s.per_vehicle["track_id"].tolist() == ["X", "Y"]
    assert s.per_vehicle["accurate"].tolist() == [True, True]


def test_matching_is_optimal_not_greedy():
    # Greedy takes A–X (3 shared) and leaves B with nothing; optimal is A–Y (2) + B–X (2).
    truth = make_truth({"A": ["a1", "a2", "a3", "a4", "a5"], "B": ["b1", "b2"]})
    result = make_result(truth, {"X": ["a1", "a2", "a3", "b1", "b2"], "Y": ["a4", "a5"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (4, 3, 3)
    assert s.idf1 == pytest.approx(4 / 7)
    assert s.idp == pytest.approx(4 / 7) and s.idr == pytest.approx(4 / 7)
    assert dict(zip(s.per_vehicle["vehicle_id"], s.per_vehicle["track_id"], strict=True)) == {
        "A": "Y",
        "B": "X",
    }
    # Only A has ≥ 3 detections; its matched track Y holds 2 of its 5.
    assert s.track_accuracy == 0.0
    assert s.id_switches == 1  # A: X X X Y Y in row (= time) order
    assert s.fragmentations == 1
    assert (s.count_error, s.n_tracks_min3, s.n_vehicles_min3) == (0, 1, 1)


def test_no_tracks_at_all():
    truth = make_truth({"A": ["a1", "a2", "a3"], "B": ["b1", "b2", "b3", "b4"]}, false=["f1"])
    s = metrics.evaluate(make_result(truth, {}), truth)
    assert (s.idtp, s.idfp, s.idfn) == (0, 0, 7)
    assert s.idf1 == 0.0 and s.idr == 0.0
    assert math.isnan(s.idp)  # no detection in any track: precision undefined
    assert s.track_accuracy == 0.0
    assert (s.count_error, s.count_error_rel) == (-2, -1.0)
    assert (s.id_switches, s.fragmentations, s.false_tracks, s.n_tracks) == (0, 0, 0, 0)
    assert s.to_dict()["idp"] is None


def test_everything_false():
    truth = make_truth({}, false=[f"f{i}" for i in range(7)])
    result = make_result(truth, {"X": ["f0", "f1", "f2", "f3"], "Y": ["f4", "f5"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (0, 6, 0)
    assert s.idf1 == 0.0 and s.idp == 0.0
    assert math.isnan(s.idr) and math.isnan(s.track_accuracy) and math.isnan(s.count_error_rel)
    assert s.false_tracks == 2
    assert s.count_error == 1  # X has ≥ 3 detections, no vehicle has
    assert s.n_vehicles == 0 and len(s.per_vehicle) == 0


def test_nothing_at_all():
    truth = make_truth({})
    s = metrics.evaluate(make_result(truth, {}), truth)
    assert (s.idtp, s.idfp, s.idfn) == (0, 0, 0)
    assert all(math.isnan(v) for v in (s.idf1, s.idp, s.idr, s.track_accuracy))


def test_track_spanning_two_vehicles():
    truth = make_truth({"A": ["a1", "a2", "a3", "a4"], "B": ["b1", "b2", "b3", "b4"]})
    result = make_result(truth, {"X": ["a1", "a2", "a3", "a4", "b1", "b2", "b3", "b4"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (4, 4, 4)
    assert s.idf1 == 0.5
    # The matched vehicle is wholly in X, but only half of X is that vehicle.
    assert s.track_accuracy == 0.0
    assert (s.id_switches, s.fragmentations) == (0, 0)
    assert (s.count_error, s.count_error_rel) == (-1, -0.5)


def test_false_detections_inside_a_track():
    a = [f"a{i}" for i in range(20)]
    truth = make_truth({"A": a}, false=["f1", "z1", "z2", "z3"])
    result = make_result(truth, {"X": [*a, "f1"], "Z": ["z1", "z2", "z3"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (20, 4, 0)
    assert s.idf1 == pytest.approx(40 / 44)
    assert s.idp == pytest.approx(20 / 24) and s.idr == 1.0
    assert s.track_accuracy == 1.0  # 20 / 21 ≥ 95 % of X is A
    assert s.false_tracks == 1  # Z
    assert s.count_error == 1


def test_one_false_detection_too_many_breaks_accuracy():
    a = [f"a{i}" for i in range(10)]
    truth = make_truth({"A": a}, false=["f1"])
    s = metrics.evaluate(make_result(truth, {"X": [*a, "f1"]}), truth)
    assert s.track_accuracy == 0.0  # 10 / 11 < 95 %
    assert s.false_tracks == 0


def test_fragmented_vehicle_with_time_order_from_detections():
    a = [f"a{i}" for i in range(6)]
    truth = make_truth({"A": a})
    result = make_result(truth, {"X": ["a0", "a1", "a4", "a5"], "Y": ["a2", "a3"]})
    s = metrics.evaluate(result, truth)
    assert (s.idtp, s.idfp, s.idfn) == (4, 2, 2)
    assert s.id_switches == 2  # X X Y Y X X
    assert s.fragmentations == 1
    assert s.per_vehicle["n_tracks"].tolist() == [2]
    # The same assignment in another time order: X X X X Y Y has one switch.
    detections = pd.DataFrame({"det_id": a, "t_on": [0.0, 1.0, 4.0, 5.0, 2.0, 3.0]})
    s = metrics.evaluate(result, truth, detections=detections)
    assert s.id_switches == 1
    assert s.fragmentations == 1


def test_unknown_assigned_detection_is_an_error():
    truth = make_truth({"A": ["a1"]})
    result = make_result(truth, {"X": ["a1"]})
    bad = replace(result, assignments=pd.DataFrame({"det_id": ["zz"], "track_id": ["X"]}))
    with pytest.raises(ValueError, match="zz"):
        metrics.evaluate(bad, truth)
    with pytest.raises(ValueError, match="gate"):
        metrics.evaluate(result, truth, gate_m=0)


# --------------------------------------------------------------------------- speed


def _trajectories(rows, id_column):
    frame = pd.DataFrame(rows, columns=[id_column, "t", "x_m", "lane", "speed_mps"])
    frame["lane"] = frame["lane"].astype(np.int32)
    if id_column == "vehicle_id":
        frame.insert(3, "y_m", 1.75)
    return frame


def test_speed_error_known():
    # Truth speed rises linearly 10 → 20 m/s over 10 s: 12.5 m/s at 2.5 s, 15 m/s at 5 s.
    truth_traj = _trajectories(
        [("A", 0.0, 0.0, 0, 10.0), ("A", 10.0, 150.0, 0, 20.0)], "vehicle_id"
    )
    truth = make_truth({"A": ["a1", "a2", "a3"], "B": ["b1"]}, trajectories=truth_traj)
    traj = _trajectories(
        [
            ("X", 2.5, 30.0, 0, 13.5),  # error 1
            ("X", 5.0, 60.0, 0, 14.0),  # error 1
            ("X", 12.0, 160.0, 0, 99.0),  # after A's truth ends: left out
            ("Y", 5.0, 60.0, 0, 50.0),  # B has no trajectory: left out
        ],
        "track_id",
    )
    result = make_result(truth, {"X": ["a1", "a2", "a3"], "Y": ["b1"]}, trajectories=traj)
    s = metrics.evaluate(result, truth)
    assert s.speed_mae_mps == pytest.approx(1.0)
    per = s.per_vehicle.set_index("vehicle_id")["speed_mae_mps"]
    assert per["A"] == pytest.approx(1.0) and math.isnan(per["B"])


def test_missing_truth_trajectories():
    truth = make_truth({"A": ["a1", "a2", "a3"]})
    traj = _trajectories([("X", 0.0, 0.0, 0, 10.0), ("X", 1.0, 10.0, 0, 10.0)], "track_id")
    s = metrics.evaluate(make_result(truth, {"X": ["a1", "a2", "a3"]}, traj), truth)
    assert s.idf1 == 1.0
    d = s.to_dict()
    for key in ("speed_mae_mps", "mota", "motp_m", "pos_idf1", "hota", "deta", "assa"):
        assert d[key] is None
    assert "n/a" in s.to_text()
    json.dumps(d)


# --------------------------------------------------------------------------- position level


def _line(ident, t0, t1, x0, speed, lane, offset=0.0):
    """Rows at whole seconds t0..t1 of an id moving at ``speed`` m/s from ``x0`` m."""
    t = np.arange(t0, t1 + 1e-9, 1.0)
    return [(ident, ti, x0 + speed * (ti - t0) + offset, lane, speed) for ti in t]


def _mot_case(truth_rows, track_rows, sensors=None, gate_m=5.0):
    truth_traj = _trajectories(truth_rows, "vehicle_id")
    vehicles = {v: [f"{v}{i}" for i in range(3)] for v in truth_traj["vehicle_id"].unique()}
    truth = make_truth(vehicles, trajectories=truth_traj)
    traj = _trajectories(track_rows, "track_id")
    result = make_result(truth, {k: [] for k in traj["track_id"].unique()}, trajectories=traj)
    return metrics.evaluate(result, truth, gate_m=gate_m, sensors=sensors)


def test_mot_exact_following():
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), _line("X", 0, 10, 0, 10, 0))
    assert (s.mota, s.pos_idf1, s.hota, s.motp_m) == (1.0, 1.0, 1.0, 0.0)
    assert (s.n_truth_samples, s.n_track_samples, s.mot_split_ids) == (11, 11, 0)


def test_mot_offset_inside_gate():
    # Similarity 1 − 2.2 / 10 = 0.78: matched at TrackEval's α = 0.05 … 0.75 (15 of 19).
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), _line("X", 0, 10, 0, 10, 0, 2.2))
    assert s.mota == 1.0 and s.pos_idf1 == 1.0
    assert s.motp_m == pytest.approx(2.2)
    assert s.hota == pytest.approx(15 / 19)


def test_mot_offset_outside_gate():
    # 6 m > 5 m gate: no CLEAR/Identity match; similarity 0.4 still counts for α ≤ 0.4.
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), _line("X", 0, 10, 0, 10, 0, 6.0))
    assert s.mota == -1.0  # (0 TP − 11 FP) / 11 truth samples
    assert s.pos_idf1 == 0.0
    assert math.isnan(s.motp_m)
    assert s.hota == pytest.approx(8 / 19)
    # A wider gate makes the same track a match.
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), _line("X", 0, 10, 0, 10, 0, 6.0), gate_m=6.5)
    assert s.mota == 1.0


def test_mot_wrong_lane_never_matches():
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), _line("X", 0, 10, 0, 10, 1))
    assert (s.mota, s.pos_idf1, s.hota) == (-1.0, 0.0, 0.0)


def test_mot_identity_switch():
    # A in lane 0, B in lane 1; X follows A for 5 s then B, Y the reverse.
    a = _line("A", 0, 9, 0, 10, 0)
    b = _line("B", 0, 9, 500, 10, 1)
    x = [("X", *r[1:]) for r in a[:5] + b[5:]]
    y = [("Y", *r[1:]) for r in b[:5] + a[5:]]
    s = _mot_case(a + b, x + y)
    assert s.mot_id_switches == 2
    assert s.mota == pytest.approx((20 - 0 - 2) / 20)
    assert s.pos_idf1 == pytest.approx(0.5)


def test_mot_only_inside_the_sensor_stretch():
    sensors = pd.DataFrame({"sensor_id": ["s0", "s1"], "x_m": [0.0, 50.0], "y_m": [0.0, 0.0]})
    s = _mot_case(_line("A", 0, 10, 0, 10, 0), [], sensors=sensors)
    assert s.n_truth_samples == 6  # x = 0, 10, …, 50 m
    assert s.mota == 0.0 and s.n_track_samples == 0


def _reference_mot(truth_traj, traj, gate_m):
    """Single-sequence TrackEval on samples built the plain way (np.interp per id)."""
    from trackeval.metrics import CLEAR, HOTA, Identity

    def samples(frame, column):
        out = []
        for ident, g in frame.groupby(column, sort=True):
            g = g.sort_values("t")
            t = np.arange(np.ceil(g["t"].min()), np.floor(g["t"].max()) + 1)
            x = np.interp(t, g["t"], g["x_m"])
            lane = g["lane"].to_numpy()[np.searchsorted(g["t"].to_numpy(), t, side="right") - 1]
            out += list(zip([ident] * t.size, t, x, lane, strict=True))
        return pd.DataFrame(out, columns=["id", "t", "x", "lane"])

    gt, tr = samples(truth_traj, "vehicle_id"), samples(traj, "track_id")
    g_code = {k: i for i, k in enumerate(sorted(gt["id"].unique()))}
    t_code = {k: i for i, k in enumerate(sorted(tr["id"].unique()))}
    data = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    seconds = sorted(set(gt["t"]) | set(tr["t"]))
    for sec in seconds:
        g, t = gt[gt["t"] == sec], tr[tr["t"] == sec]
        d = np.abs(g["x"].to_numpy()[:, None] - t["x"].to_numpy()[None, :])
        same = g["lane"].to_numpy()[:, None] == t["lane"].to_numpy()[None, :]
        data["similarity_scores"].append(np.where(same, np.maximum(0, 1 - d / (2 * gate_m)), 0))
        data["gt_ids"].append(np.array([g_code[i] for i in g["id"]], dtype=int))
        data["tracker_ids"].append(np.array([t_code[i] for i in t["id"]], dtype=int))
    data.update(
        num_timesteps=len(seconds),
        num_gt_ids=len(g_code),
        num_tracker_ids=len(t_code),
        num_gt_dets=len(gt),
        num_tracker_dets=len(tr),
    )
    quiet = {"PRINT_CONFIG": False}
    clear = CLEAR(quiet).eval_sequence(data)
    ident = Identity(quiet).eval_sequence(data)
    hota = HOTA().eval_sequence(data)
    return clear["MOTA"], clear["IDSW"], ident["IDF1"], float(np.mean(hota["HOTA"]))


def _random_scene(rng, n_vehicles=24, duration=120.0):
    """Vehicles at constant speeds (overtaking through each other in a lane included)."""
    truth_rows, track_rows = [], []
    for v in range(n_vehicles):
        t0 = rng.uniform(0, duration)
        speed = rng.uniform(8, 20)
        lane = int(rng.integers(0, 2))
        t = np.sort(rng.uniform(t0, t0 + 30, 12))
        t = np.concatenate([[t0], t, [t0 + 30]])
        for ti in t:
            truth_rows.append((f"v{v}", ti, speed * (ti - t0), lane, speed))
        # The track: noisy positions at fewer times, sometimes cut in two.
        cut = rng.uniform(t0, t0 + 30) if rng.random() < 0.3 else np.inf
        for ti in np.sort(rng.uniform(t0, t0 + 30, 8)):
            k = f"k{v}" if ti < cut else f"k{v}b"
            track_rows.append((k, ti, speed * (ti - t0) + rng.normal(0, 2.5), lane, speed))
    for f in range(4):  # false tracks
        t0, x0 = rng.uniform(0, duration), rng.uniform(0, 300)
        for ti in (t0, t0 + 5):
            track_rows.append((f"f{f}", ti, x0 + 10 * (ti - t0), int(rng.integers(0, 2)), 10))
    return _trajectories(truth_rows, "vehicle_id"), _trajectories(track_rows, "track_id")


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("max_ids", [2000, 12])
def test_components_give_the_single_sequence_figures(seed, max_ids, monkeypatch):
    """Scoring components as separate sequences (packed or not) changes nothing."""
    monkeypatch.setattr(metrics, "MAX_SEQUENCE_IDS", max_ids)
    truth_traj, traj = _random_scene(np.random.default_rng(seed))
    s = _score_scene(truth_traj, traj)
    mota, idsw, idf1, hota = _reference_mot(truth_traj, traj, 5.0)
    assert s.mot_split_ids == 0
    assert s.mota == pytest.approx(mota)
    assert s.mot_id_switches == idsw
    assert s.pos_idf1 == pytest.approx(idf1)
    assert s.hota == pytest.approx(hota)


@pytest.mark.parametrize("seed", [1, 2])
def test_components_cut_into_windows_are_reported(seed, monkeypatch):
    """Windows cut ids in two: reported, and position IDF1 can only rise (more freedom)."""
    monkeypatch.setattr(metrics, "MAX_SEQUENCE_IDS", 4)
    truth_traj, traj = _random_scene(np.random.default_rng(seed))
    s = _score_scene(truth_traj, traj)
    mota, _, idf1, hota = _reference_mot(truth_traj, traj, 5.0)
    assert s.mot_split_ids > 0
    assert s.pos_idf1 >= idf1 - 1e-12
    assert s.pos_idf1 == pytest.approx(idf1, abs=0.05)
    assert s.hota == pytest.approx(hota, abs=0.05)
    assert s.mota == pytest.approx(mota, abs=0.05)


def _score_scene(truth_traj, traj):
    vehicles = {v: [f"{v}_0"] for v in truth_traj["vehicle_id"].unique()}
    truth = make_truth(vehicles, trajectories=truth_traj)
    return metrics.evaluate(make_result(truth, {}, trajectories=traj), truth)


def test_trackeval_runs_quietly_under_numpy2(capsys):
    """TrackEval 1.3.0 works with the project's NumPy 2 and prints nothing when asked."""
    from trackeval.metrics import CLEAR, HOTA, Identity

    assert int(np.__version__.split(".")[0]) >= 2
    data = {
        "num_timesteps": 2,
        "num_gt_ids": 1,
        "num_tracker_ids": 1,
        "num_gt_dets": 2,
        "num_tracker_dets": 2,
        "gt_ids": [np.array([0]), np.array([0])],
        "tracker_ids": [np.array([0]), np.array([0])],
        "similarity_scores": [np.array([[1.0]]), np.array([[1.0]])],
    }
    quiet = {"PRINT_CONFIG": False}
    assert CLEAR(quiet).eval_sequence(data)["MOTA"] == 1.0
    assert Identity(quiet).eval_sequence(data)["IDF1"] == 1.0
    assert np.mean(HOTA().eval_sequence(data)["HOTA"]) == 1.0
    assert capsys.readouterr().out == ""


# --------------------------------------------------------------------------- invariants

cases = st.integers(0, 6).flatmap(
    lambda n_v: st.lists(
        st.tuples(st.integers(-1, n_v - 1) if n_v else st.just(-1), st.integers(-1, 5)),
        max_size=40,
    )
)


def _case(rows):
    vehicles: dict[str, list[str]] = {}
    false, tracks = [], {}
    for i, (v, k) in enumerate(rows):
        d = f"d{i}"
        (vehicles.setdefault(f"v{v}", []) if v >= 0 else false).append(d)
        if k >= 0:
            tracks.setdefault(f"k{k}", []).append(d)
    truth = make_truth(vehicles, false=false)
    return truth, make_result(truth, tracks)


@settings(max_examples=150, deadline=None)
@given(cases)
def test_idtp_is_the_optimum_and_bounded(rows):
    truth, result = _case(rows)
    s = metrics.evaluate(result, truth)
    assert 0 <= s.idtp <= min(s.n_truth_detections, s.n_track_detections)
    # Brute force: dense assignment over the full contingency.
    merged = truth.detections.merge(result.assignments, on="det_id")
    both = merged[(merged["vehicle_id"] != "") & (merged["track_id"] != "")]
    table = pd.crosstab(both["vehicle_id"], both["track_id"])
    best = 0
    if table.size:
        r, c = linear_sum_assignment(table.to_numpy(), maximize=True)
        best = int(table.to_numpy()[r, c].sum())
    assert s.idtp == best
    assert s.idfp + s.idtp == s.n_track_detections
    assert s.idfn + s.idtp == s.n_truth_detections


@settings(max_examples=100, deadline=None)
@given(cases, st.randoms(use_true_random=False))
def test_permuting_track_ids_changes_nothing(rows, random):
    truth, result = _case(rows)
    names = sorted(set(result.tracks["track_id"]))
    shuffled = names[:]
    random.shuffle(shuffled)
    rename = dict(zip(names, shuffled, strict=True)) | {"": ""}
    renamed = io.Result(
        result.assignments.assign(track_id=result.assignments["track_id"].map(rename)),
        result.tracks.assign(track_id=result.tracks["track_id"].map(rename)),
        result.trajectories,
    )
    assert metrics.evaluate(renamed, truth).to_dict() == metrics.evaluate(result, truth).to_dict()


@settings(max_examples=100, deadline=None)
@given(cases)
def test_the_truth_itself_scores_perfectly(rows):
    truth, _ = _case(rows)
    d = truth.detections
    tracks = {
        f"k_{v}": d.loc[d["vehicle_id"] == v, "det_id"].tolist()
        for v in d["vehicle_id"].unique()
        if v
    }
    s = metrics.evaluate(make_result(truth, tracks), truth)
    if s.n_truth_detections:
        assert s.idf1 == s.idp == s.idr == 1.0
    assert (s.id_switches, s.fragmentations, s.false_tracks, s.count_error) == (0, 0, 0, 0)
    if s.n_vehicles_min3:
        assert s.track_accuracy == 1.0


# --------------------------------------------------------------------------- presentation


def test_scores_presentation():
    truth = make_truth({"A": ["a1", "a2", "a3"]})
    s = metrics.evaluate(make_result(truth, {"X": ["a1", "a2", "a3"]}), truth)
    series = s.to_series()
    assert series["idf1"] == 1.0 and series["idtp"] == 3
    d = s.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert set(d) == set(series.index)
    assert isinstance(d["idtp"], int) and isinstance(d["idf1"], float)
    text = s.to_text()
    assert "idf1" in text and "1.0000" in text and "gate 5 m" in text


# --------------------------------------------------------------------------- identity events


def test_identity_events_known_case():
    result, truth, detections, sensors = make_event_case()
    events = metrics.identity_events(result, truth, detections, sensors)
    assert list(events.columns) == [
        "det_id", "t", "x_m", "lane", "event", "track_id", "vehicle_id"
    ]  # fmt: skip
    got = {(e, d) for e, d in zip(events["event"], events["det_id"], strict=True)}
    assert got == {
        ("switch", "a3"),
        ("switch", "b3"),
        ("switch", "e1"),
        ("break", "a3"),
        ("break", "b3"),
        ("break", "c3"),
        ("false", "f1"),
    }
    a3 = events[(events["det_id"] == "a3") & (events["event"] == "switch")].iloc[0]
    assert (a3["t"], a3["x_m"], a3["lane"], a3["track_id"], a3["vehicle_id"]) == (
        3.0,
        30.0,
        0,
        "Y",
        "A",
    )
    f1 = events[events["event"] == "false"].iloc[0]
    assert (f1["track_id"], f1["vehicle_id"], f1["x_m"]) == ("X", "", 30.0)
    assert events["event"].tolist() == ["switch"] * 3 + ["break"] * 3 + ["false"]
    # Breaks are what evaluate counts as identity switches (per vehicle, over time).
    s = metrics.evaluate(result, truth, detections=detections)
    assert (events["event"] == "break").sum() == s.id_switches == 3


def test_identity_events_lane_from_the_truth_trajectory():
    trajectories = pd.DataFrame(
        {
            "vehicle_id": ["A", "A"],
            "t": [0.0, 10.0],
            "x_m": [-15.0, 135.0],
            "y_m": 5.25,
            "lane": 1,
            "speed_mps": 15.0,
        }
    )
    result, truth, detections, sensors = make_event_case(trajectories)
    events = metrics.identity_events(result, truth, detections, sensors)
    lanes = dict(zip(events["det_id"] + events["event"], events["lane"], strict=True))
    # A's truth says lane 1; B has no truth trajectory: the detection's own reading (lane 0).
    assert lanes["a3switch"] == lanes["a3break"] == 1
    assert lanes["b3switch"] == lanes["b3break"] == 0


def test_identity_events_of_a_perfect_result_are_none():
    _, truth, detections, sensors = make_event_case()
    perfect = make_result(
        truth,
        {v: truth.detections.loc[truth.detections["vehicle_id"] == v, "det_id"].tolist()
         for v in "ABCDE"},
    )  # fmt: skip
    events = metrics.identity_events(perfect, truth, detections, sensors)
    assert events.empty and "event" in events.columns


def test_identity_events_with_no_vehicle_or_no_track():
    """Only false detections in the truth (a quiet road), or no track in the result."""
    _, _, detections, sensors = make_event_case()
    false_only = make_truth({}, false=detections["det_id"].tolist())
    events = metrics.identity_events(
        make_result(false_only, {"X": ["a1", "a2"]}), false_only, detections, sensors
    )
    assert set(events["event"]) == {"false"} and set(events["vehicle_id"]) == {""}
    _, truth, _, _ = make_event_case()
    events = metrics.identity_events(make_result(truth, {}), truth, detections, sensors)
    assert events.empty and "vehicle_id" in events.columns
