"""Sliding windows: grid, carried tracks, stitching invariants and agreement with the global
optimum."""

from __future__ import annotations

import json
import os
import time
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from conftest import make_scene

from flowtrack import io, metrics, windows
from flowtrack.cli import EXIT_BAD_INPUT, EXIT_OK, main
from flowtrack.costs import FOLLOW_SPEED_MPS, LinkModel
from flowtrack.flow import FlowTracker
from flowtrack.graph import EdgeKind, build_graph
from flowtrack.layout import Layout
from flowtrack.simulate import simulate
from flowtrack.solvers import solve_flow
from flowtrack.windows import (
    WindowedFlowTracker,
    _share,
    assignment_changes,
    available_jobs,
    window_grid,
)

# Small windows so that the toy scenes (≈ 20 s of traffic) cross several boundaries.
SMALL = {"window_s": 6.0, "overlap_s": 2.0}


@pytest.fixture(scope="module")
def stopgo():
    """Five minutes of stop-and-go on 400 m of two lanes: (sensors, detections, truth)."""
    sim = simulate(scenario="stopgo", duration_s=300.0, road={"length_m": 400.0}, seed=3)
    return sim.sensors, sim.detections, sim.truth


def _chain_ok(layout: Layout, detections: pd.DataFrame, labels: np.ndarray) -> bool:
    """Every track visits sensors in strictly increasing (x, line) rank."""
    rank = np.lexsort((layout.line, layout.x_m)).argsort()[layout.index_of(detections.sensor_id)]
    t = detections["t_on"].to_numpy()
    rows = np.flatnonzero(labels >= 0)
    rows = rows[np.lexsort((t[rows], rank[rows], labels[rows]))]
    same = labels[rows][1:] == labels[rows][:-1]
    return bool(np.all(np.diff(rank[rows])[same] > 0))


def test_grid_covers_the_data_and_commits_mid_overlap():
    grid = window_grid(3.0, 250.0, 60.0, 20.0)
    assert grid["start"].iloc[0] == 3.0 and grid["end"].iloc[-1] >= 250.0
    assert np.allclose(np.diff(grid["start"]), 40.0)
    assert np.allclose(grid["commit"].iloc[:-1], grid["end"].iloc[:-1] - 10.0)
    assert np.isinf(grid["commit"].iloc[-1])
    shifted = window_grid(3.0, 250.0, 60.0, 20.0, origin_s=33.0)
    assert shifted["start"].iloc[0] == -7.0  # the last grid start at or before the data
    assert len(window_grid(0.0, 10.0, 60.0, 20.0)) == 1
    for bad in ({"window_s": 0.0}, {"overlap_s": 60.0}, {"overlap_s": -1.0}):
        with pytest.raises(ValueError):
            window_grid(0.0, 10.0, **{"window_s": 60.0, "overlap_s": 20.0, **bad})


def test_carried_detections_are_forced_in_and_never_linked_into(scene):
    _, layout, detections, _ = scene
    carried = np.array([3, 10, 25])
    graph = build_graph(detections, layout, carried=carried)
    links = graph.links()
    targets = graph.node_detection(graph.head[links])
    assert not np.isin(targets, carried).any()
    n = graph.n_detections
    entry, exit_ = graph.cost[n : 2 * n], graph.cost[2 * n : 3 * n]
    assert np.allclose(entry[carried], -exit_[carried] - 1.0)
    flow = solve_flow(graph).flow
    assert (flow[carried] == 1).all() and (flow[n + carried] == 1).all()
    # Otherwise it is the plain graph, less the links into carried detections.
    plain = build_graph(detections, layout)
    into = np.isin(plain.node_detection(plain.head), carried) & np.isin(
        plain.kind, [EdgeKind.LINK, EdgeKind.LANE_CHANGE]
    )
    assert np.array_equal(plain.tail[~into], graph.tail)
    assert np.array_equal(plain.head[~into], graph.head)
    same = np.ones(graph.n_edges, dtype=bool)
    same[n + carried] = False
    assert np.array_equal(plain.cost[~into][same], graph.cost[same])


@pytest.mark.parametrize("kw", [{}, {"stagger_m": 7.5}])
def test_one_window_over_everything_is_the_global_optimum(kw):
    sensors, detections, _ = make_scene(4, n_vehicles=40, n_false=10, **kw)
    flow = FlowTracker().fit(detections, sensors)
    windowed = WindowedFlowTracker(window_s=1e4).fit(detections, sensors)
    assert len(windowed.windows_) == 1
    assert np.array_equal(flow.labels_, windowed.labels_)


def test_one_window_on_simulated_stopgo_is_the_global_optimum(stopgo):
    sensors, detections, _ = stopgo
    flow = FlowTracker().fit(detections, sensors)
    windowed = WindowedFlowTracker(window_s=1e4).fit(detections, sensors)
    assert np.array_equal(flow.labels_, windowed.labels_)
    # Both estimate the clocks from the same bare chains (no satellites in the clock sweep:
    # attached there, they moved this case's offsets).
    assert np.array_equal(flow.detection_offsets_, windowed.detection_offsets_)


def test_stitching_invariants_on_a_clean_scene():
    # No faults: every vehicle must come out as exactly one track across ~10 boundaries.
    sensors, detections, truth = make_scene(
        2, n_vehicles=30, p_miss=0.0, n_false=0, p_side_error=0.0, lane_change_fraction=0.0
    )
    tracker = WindowedFlowTracker(**SMALL).fit(detections, sensors)
    labels = tracker.labels_
    assert len(tracker.windows_) >= 5 and tracker.windows_["carried"].iloc[1:].gt(0).all()
    assert (labels >= 0).all()  # nothing lost at a boundary
    pairs = np.unique(np.stack([labels, truth]), axis=1)
    assert pairs.shape[1] == np.unique(truth).size == np.unique(labels).size
    assert _chain_ok(Layout.from_frame(sensors), detections, labels)


@pytest.mark.parametrize("seed", [1, 5])
def test_stitching_invariants_with_faults(seed):
    sensors, detections, _ = make_scene(seed, n_vehicles=40, n_false=12)
    tracker = WindowedFlowTracker(**SMALL).fit(detections, sensors)
    labels, layout = tracker.labels_, Layout.from_frame(sensors)
    assert labels.shape == (len(detections),)
    # A chain never holds a sensor twice (satellites, e.g. a split's second part, may).
    assert _chain_ok(layout, detections, np.where(tracker.satellite_, -1, labels))
    # Identities are carried: the windowed result is the global one up to a few links.
    flow = FlowTracker().fit(detections, sensors)
    t = detections["t_on"].to_numpy()
    assert assignment_changes(labels, flow.labels_, t) < 0.02
    # The contract's tables come out with one row per detection and consistent tracks.
    result = tracker.result_
    assert len(result.assignments) == len(detections)
    assert result.tracks["n_detections"].sum() == (labels >= 0).sum()


def test_identity_is_carried_while_slow_vehicles_wait_between_sensors():
    # At 0.8 m/s a vehicle takes 19 s from one cross-section to the next: several 6 s windows
    # pass with nothing to decide for it, and it must come out whole. Cars only (seed 1), so
    # that the occupancy speed is the vehicle's: a window prices the exit at its end with it.
    sensors, detections, truth = make_scene(
        1,
        n_vehicles=4,
        headway_s=40.0,
        speed_mps=0.8,
        speed_spread=0.02,
        p_miss=0.0,
        n_false=0,
        p_side_error=0.0,
        lane_change_fraction=0.0,
    )
    tracker = WindowedFlowTracker(**SMALL).fit(detections, sensors)
    assert len(tracker.windows_) > 20
    pairs = np.unique(np.stack([tracker.labels_, truth]), axis=1)
    assert pairs.shape[1] == np.unique(truth).size == np.unique(tracker.labels_).size
    flow = FlowTracker().fit(detections, sensors)
    assert assignment_changes(tracker.labels_, flow.labels_, detections["t_on"].to_numpy()) == 0


def test_empty_windows_and_empty_input(scene, monkeypatch):
    sensors, _, detections, _ = scene
    late = detections.copy()
    late[["t_on", "t_off"]] += 500.0  # a gap of several windows with no detection
    both = pd.concat([detections, late], ignore_index=True)
    both["det_id"] = [f"d{i}" for i in range(len(both))]
    tracker = WindowedFlowTracker(window_s=20.0, overlap_s=5.0).fit(both, sensors)
    glob = FlowTracker().fit(both, sensors).labels_
    assert assignment_changes(tracker.labels_, glob, both["t_on"].to_numpy()) < 0.02
    # The gap's windows have nothing open: not listing them changes nothing.
    every = window_grid(*both["t_on"].agg(["min", "max"]), 20.0, 5.0)
    monkeypatch.setattr(windows, "window_grid", lambda *a, times=None, **k: window_grid(*a, **k))
    full = WindowedFlowTracker(window_s=20.0, overlap_s=5.0).fit(both, sensors)
    assert len(full.windows_) == len(every) >= len(tracker.windows_) + 10
    assert (full.windows_["free"] == 0).sum() >= 10
    assert np.array_equal(full.labels_, tracker.labels_)
    assert np.array_equal(full.satellite_, tracker.satellite_)
    assert np.array_equal(full.detection_offsets_, tracker.detection_offsets_)

    empty = WindowedFlowTracker().fit(detections.iloc[:0], sensors)
    assert empty.labels_.size == 0 and empty.n_tracks_ == 0
    assert len(empty.result_.assignments) == 0


def test_a_gap_of_a_year_costs_nothing():
    """Only the windows near detections are solved: a year without data between two
    stretches takes a few windows, and the first stretch comes out as if alone."""
    sensors, detections, _ = make_scene(3, n_vehicles=30)
    late = detections.copy()
    late[["t_on", "t_off"]] += 365 * 86400.0
    both = pd.concat([detections, late], ignore_index=True)
    both["det_id"] = [f"d{i}" for i in range(len(both))]
    tracker = WindowedFlowTracker().fit(both, sensors)
    assert len(tracker.windows_) <= 8
    alone = WindowedFlowTracker().fit(detections, sensors)
    n, t = len(detections), detections["t_on"].to_numpy()
    assert assignment_changes(tracker.labels_[:n], alone.labels_, t) == 0
    assert (tracker.labels_[n:] >= 0).mean() > 0.9


def test_light_traffic_with_windows_of_false_detections_only():
    """30 veh/h/lane: some windows hold nothing but false detections (no chain at all)."""
    sim = simulate(
        scenario="free",
        duration_s=300.0,
        road={"length_m": 500.0},
        traffic={"demand_veh_h_lane": 30.0},
        seed=1,
    )
    tracker = WindowedFlowTracker().fit(sim.detections, sim.sensors)
    scores = metrics.evaluate(tracker.result_, sim.truth, detections=sim.detections)
    assert scores.idf1 > 0.95


def test_deterministic(scene):
    sensors, _, detections, _ = scene
    runs = [WindowedFlowTracker(**SMALL).fit(detections, sensors).labels_ for _ in range(2)]
    assert np.array_equal(*runs)


def test_progress_never_steps_back(scene):
    sensors, _, detections, _ = scene
    calls = []
    tracker = WindowedFlowTracker(**SMALL, progress=lambda *c: calls.append(c))
    tracker.fit(detections, sensors)
    done, total = np.array(calls).T
    assert np.all(np.diff(done) >= 0) and np.all(done <= total)
    assert done[-1] == total[-1] == len(tracker.sweeps_) * len(tracker.windows_)
    # A later sweep whose grid has one window more (the clock correction moved an end).
    calls.clear()
    first, second = (
        _share(lambda *c: calls.append(c), 0, 2),
        _share(lambda *c: calls.append(c), 5, 1),
    )
    for k in range(5):
        first(k + 1, 5)
    for k in range(6):
        second(k + 1, 6)
    done, total = np.array(calls).T
    assert np.all(np.diff(done) > 0) and done[-1] == total[-1] == 11


def test_windows_look_a_whole_window_ahead_only_behind_a_queue():
    # Carried heads: one that can still go on, at 12 m/s; one in a queue (3 m/s) that can
    # still go on; one in a queue too old to reach anything open; and one in a queue that
    # reaches only the detections open since the previous commit (90 s), not this one's.
    p = SimpleNamespace(
        t=np.array([95.0, 90.0, 10.0, 85.0]),
        reach_s=np.array([5.0, 50.0, 50.0, 10.0]),
        speed=np.array([12.0, 3.0, 0.5, 3.0]),
        stride_s=40.0,
        window_s=60.0,
    )
    end, commit = 140.0, 130.0
    state = SimpleNamespace(heads=np.array([0, 2]))
    assert windows._window_end(p, state, end, commit) == end
    state.heads = np.array([0, 3])
    assert windows._window_end(p, state, end, commit) == commit + 60.0
    state.heads = np.array([0, 1, 2])
    assert windows._window_end(p, state, end, commit) == commit + 60.0
    p.speed[1] = windows.QUEUE_SPEED_MPS
    assert windows._window_end(p, state, end, commit) == end


@pytest.mark.parametrize(
    "n_passes, follow_speed_mps, shift, to_global",
    [(1, 0.0, 0.005, 0.005), (3, 0.0, 0.005, 0.01), (3, FOLLOW_SPEED_MPS, 0.005, 0.01)],
)
def test_grid_shift_changes_few_assignments_on_stopgo(
    stopgo, n_passes, follow_speed_mps, shift, to_global
):
    # The 0.5 %: with one sweep 0.30 % here (0.24 % from one window over
    # everything), with three without following 0.27 % (0.35 %; 1.10 % and 1.11 % when the
    # passes ran inside each window, re-costed from the window's own tracks), and the
    # default, with followers predicted from their leaders' tracks, 0.28 % (0.38 %). Before
    # the sensors were measured again from each sweep (recalibrate) the default moved
    # 0.26 % (0.40 %), before the sweeps kept the previous sweep's links
    # (LinkModel.keep_nats) 0.44 % (0.48 %), and before windows in queues looked a whole
    # window ahead (windows.QUEUE_SPEED_MPS) 0.67 % (0.57 %). Other seeds move more with
    # following: two of ten over 0.5 % (benchmarks/bench_windows.py --only shift-small
    # --seeds 1 2 3 4 5 6 7 8 9 10).
    sensors, detections, _ = stopgo
    t = detections["t_on"].to_numpy()
    model = LinkModel(follow_speed_mps=follow_speed_mps)
    base = WindowedFlowTracker(model=model, n_passes=n_passes).fit(detections, sensors)
    shifted = WindowedFlowTracker(model=model, n_passes=n_passes, origin_s=float(t.min()) + 30.0)
    shifted.fit(detections, sensors)
    assert len(base.windows_) >= 6
    changed = assignment_changes(
        base.labels_, shifted.labels_, t, base.satellite_, shifted.satellite_
    )
    assert changed < shift
    # And both stay close to the single global optimum.
    glob = FlowTracker(model=model, n_passes=n_passes).fit(detections, sensors)
    assert (
        assignment_changes(base.labels_, glob.labels_, t, base.satellite_, glob.satellite_)
        < to_global
    )
    # The first sweep, on the true times, gives the clocks; one pass still needs a sweep on
    # corrected times.
    kinds = ["clocks", "detections"] if n_passes == 1 else ["clocks"] + ["tracks"] * (n_passes - 1)
    assert base.sweeps_["kind"].tolist() == kinds
    assert base.windows_["passes"].eq(max(n_passes - 1, 1)).all()


def test_assignment_changes_counts_where_tracks_differ():
    t = np.arange(6.0)
    a = np.array([0, 0, 0, 1, 1, 1])
    assert assignment_changes(a, a + 7, t) == 0.0  # numbering does not matter
    cut = np.array([0, 2, 2, 1, 1, 1])  # a track cut in two: one change, where it is cut
    assert assignment_changes(a, cut, t) == pytest.approx(1 / 6)
    mixed = np.array([0, 0, 1, 1, 0, 1])  # {0, 1, 4} and {2, 3, 5}: 2, 3, 4, 5 change
    assert assignment_changes(a, mixed, t) == pytest.approx(4 / 6)
    false = np.array([0, 0, 0, 1, 1, -1])
    assert assignment_changes(a, false, t) == pytest.approx(1 / 6)
    assert assignment_changes(a[:0], a[:0], t[:0]) == 0.0
    # A satellite is judged by the track it hangs on, not by its place in the time order.
    sat = np.array([False, True, False, False, False, False])
    assert assignment_changes(a, a + 1, t, sat, sat) == 0.0
    assert assignment_changes(a, a, t, sat, None) == pytest.approx(2 / 6)  # itself and next
    moved = np.array([0, 1, 0, 1, 1, 1])
    assert assignment_changes(a, moved, t, sat, sat) == pytest.approx(1 / 6)


def test_model_and_options_are_used(scene):
    sensors, _, detections, _ = scene
    strict = WindowedFlowTracker(model=LinkModel(p_break=1e-9), max_skip=1, **SMALL)
    labels = strict.fit(detections, sensors).labels_
    assert labels.shape == (len(detections),)
    with pytest.raises(ValueError):
        WindowedFlowTracker(n_jobs=3).fit(detections, sensors)


def test_two_processes_give_the_sequential_result():
    sensors, detections, _ = make_scene(3, n_vehicles=60, n_false=15)
    kw = {"window_s": 6.0, "overlap_s": 2.0}
    one = WindowedFlowTracker(**kw).fit(detections, sensors)
    two = WindowedFlowTracker(n_jobs=2, **kw).fit(detections, sensors)
    assert len(one.windows_) >= 8
    assert np.array_equal(one.labels_, two.labels_)
    assert one.windows_["window"].tolist() == two.windows_["window"].tolist()
    assert two.windows_["process"].sum() > 0  # the worker's decisions were taken over
    timing = ["build_s", "solve_s", "process"]
    pd.testing.assert_frame_equal(
        one.windows_.drop(columns=timing), two.windows_.drop(columns=timing)
    )
    assert two.sweeps_["kind"].tolist() == ["clocks", "tracks", "tracks"]
    assert one.sweeps_["changed"].tolist() == two.sweeps_["changed"].tolist()
    # The build time counts every window of every sweep and the sweeps' predictors.
    assert two.timings_["build"] == pytest.approx(
        two.sweeps_["build_s"].sum() + two.sweeps_["predictor_s"].sum()
    )
    corrected = two.sweeps_["kind"] != "clocks"
    assert two.windows_["build_s"].sum() == pytest.approx(two.sweeps_["build_s"][corrected].sum())


def _killed(first):
    os._exit(3)  # as the kernel's out-of-memory killer would end the worker


def _failing(first):
    raise MemoryError("the worker ran out of memory")


def _refused(self, *args, **kwargs):
    raise OSError(12, "Cannot allocate memory")  # fork() refused


@pytest.mark.parametrize("failure", ["killed", "failing", "refused"])
def test_a_failed_worker_leaves_its_windows_to_this_process(monkeypatch, failure):
    """A worker killed, failing or never forked is warned about once, this process solves
    its windows to the sequential result, and the later sweeps run in one process."""
    sensors, detections, _ = make_scene(3, n_vehicles=60, n_false=15)
    kw = {"window_s": 6.0, "overlap_s": 2.0}
    seen: list = []
    one = WindowedFlowTracker(**kw).fit(detections, sensors)
    if failure == "refused":
        monkeypatch.setattr(windows.ProcessPoolExecutor, "submit", _refused)
    else:  # the forked worker runs the module's function
        monkeypatch.setattr(windows, "_speculate", _killed if failure == "killed" else _failing)
    with pytest.warns(RuntimeWarning, match="second process solving windows failed") as caught:
        two = WindowedFlowTracker(n_jobs=2, progress=lambda *a: seen.append(a), **kw)
        two.fit(detections, sensors)
    assert len(caught) == 1  # the first sweep's; the others ran in one process
    assert np.array_equal(one.labels_, two.labels_)
    assert two.windows_["process"].sum() == 0
    timing = ["build_s", "solve_s"]
    pd.testing.assert_frame_equal(
        one.windows_.drop(columns=timing), two.windows_.drop(columns=timing)
    )
    done = [d for d, _ in seen]
    assert done == sorted(done) and seen[-1][0] == seen[-1][1]


_SPECULATE = windows._speculate


def _slow(first):
    time.sleep(3.0)  # a worker slower than this process's whole grid
    return _SPECULATE(first)


def test_this_process_goes_on_while_the_worker_is_slow(monkeypatch):
    """While the worker runs, this process solves the next windows in order; whatever it
    has solved when the worker ends, the result is the sequential one."""
    sensors, detections, _ = make_scene(3, n_vehicles=60, n_false=15)
    kw = {"window_s": 6.0, "overlap_s": 2.0}
    one = WindowedFlowTracker(**kw).fit(detections, sensors)
    monkeypatch.setattr(windows, "_speculate", _slow)
    two = WindowedFlowTracker(n_jobs=2, **kw).fit(detections, sensors)
    assert np.array_equal(one.labels_, two.labels_)
    assert np.array_equal(one.satellite_, two.satellite_)
    # It solved every window itself before the worker was done.
    assert two.windows_["process"].sum() == 0


@pytest.mark.parametrize("n_passes, follow_speed_mps", [(1, 0.0), (2, 15.0)])
def test_two_processes_on_stopgo(stopgo, n_passes, follow_speed_mps):
    # Two sweeps with following: the worker predicts followers from the sweep's predictor.
    sensors, detections, _ = stopgo
    model = LinkModel(follow_speed_mps=follow_speed_mps)
    kw = {"window_s": 30.0, "overlap_s": 10.0, "n_passes": n_passes, "model": model}
    one = WindowedFlowTracker(**kw).fit(detections, sensors)
    two = WindowedFlowTracker(n_jobs=2, **kw).fit(detections, sensors)
    # Whether or not the repair met the worker within these 5 minutes, the result is the same.
    assert np.array_equal(one.labels_, two.labels_)
    assert np.array_equal(one.satellite_, two.satellite_)


# --------------------------------------------------------------------------- flowtrack solve


@pytest.fixture
def case_files(tmp_path, scene):
    sensors, _, detections, _ = scene
    sensors.to_csv(tmp_path / "sensors.csv", index=False)
    detections.to_csv(tmp_path / "detections.csv", index=False)
    return tmp_path / "detections.csv", tmp_path / "sensors.csv", detections


def test_cli_solve_flow_is_the_windowed_tracker(case_files, tmp_path, capsys):
    detections_csv, sensors_csv, detections = case_files
    out = tmp_path / "out"
    args = ["solve", str(detections_csv), "--layout", str(sensors_csv), "-o", str(out)]
    code = main([*args, "--window", "6s", "--overlap", "2000ms", "--solver", "ortools", "--json"])
    assert code == EXIT_OK
    captured = capsys.readouterr()
    assert captured.err == ""  # no progress bar when stderr is not a terminal
    summary = json.loads(captured.out)
    assert summary["seconds"] > 0 and summary["vehicles"] > 0
    result = io.read_result(out, detections["det_id"].to_numpy())
    sensors = io.read_sensors(sensors_csv)
    direct = WindowedFlowTracker(**SMALL, solver="ortools").fit(
        io.read_detections(detections_csv, sensors), sensors
    )
    got = result.assignments.set_index("det_id").loc[detections["det_id"], "track_id"]
    want = direct.result_.assignments.set_index("det_id").loc[detections["det_id"], "track_id"]
    assert (got.fillna("").to_numpy() == want.fillna("").to_numpy()).all()
    # The default method is flow; the text summary names it.
    assert main(args) == EXIT_OK
    assert "solved by flow" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--window", "soon"], "cannot read 'soon'"),
        (["--window", ""], "cannot read ''"),
        (["--window", "10s", "--overlap", "10s"], "--overlap < --window"),
        (["--method", "km", "--window", "60s"], "--window: only for --method flow"),
        (["--motion", "ca"], "constant-velocity"),
        (["--clock-memory", "-1"], "--clock-memory must be a number of vehicles >= 0"),
        (["--method", "km", "--clock-memory", "21"], "--clock-memory: only for --method flow"),
        (["--method", "lp", "--no-exchanges"], "--no-exchanges: only for --method flow"),
        (["--method", "km", "--no-follow"], "--no-follow: only for --method flow"),
        (["--method", "lp", "--no-gains"], "--no-gains: only for --method flow"),
        (["--method", "km", "--calibrate-once"], "--calibrate-once: only for --method flow"),
        (["--sweeps", "0"], "--sweeps must be 1 or more"),
        (["--method", "km", "--sweeps", "2"], "--sweeps: only for --method flow"),
        (["--sweeps", "1", "--no-gains"], "--no-gains: not with --sweeps 1"),
        (["--sweeps", "1", "--calibrate-once"], "--calibrate-once: not with --sweeps 1"),
        (["--sweeps", "1", "--clock-memory", "5", "--no-follow"], "--clock-memory, --no-follow"),
    ],
)
def test_cli_solve_rejects_bad_options(case_files, tmp_path, capsys, extra, message):
    detections_csv, sensors_csv, _ = case_files
    args = ["solve", str(detections_csv), "--layout", str(sensors_csv), "-o", str(tmp_path / "o")]
    assert main([*args, *extra]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_cli_clock_memory_reaches_the_tracker():
    """``--clock-memory 0`` is one clock offset per sensor, ``N`` a running median over N,
    and without the flag the tracker's default stands."""
    from flowtrack.cli import _solve_options, build_parser

    def options(*extra):
        args = build_parser().parse_args(["solve", "d.csv", "--layout", "s.csv", "-o", "o", *extra])
        return _solve_options(args)

    assert options("--clock-memory", "0")["clock_memory"] is None
    assert options("--clock-memory", "7")["clock_memory"] == 7
    assert "clock_memory" not in options()
    assert options("--no-exchanges")["exchanges"] is False
    assert "exchanges" not in options()
    assert options("--no-follow")["model"].follow_speed_mps == 0
    assert "model" not in options()  # the default LinkModel: following on
    assert options("--no-gains")["calibrate_gains"] is False
    assert "calibrate_gains" not in options()  # the tracker's default: gains calibrated
    assert options("--calibrate-once")["recalibrate"] is False
    assert "recalibrate" not in options()  # the tracker's default: measured again
    assert LinkModel().follow_speed_mps == FOLLOW_SPEED_MPS > 0
    two = options("--sweeps", "2")
    assert two["n_passes"] == 2 and "calibrate_clocks" not in two  # calibrated, as by default
    one = options("--sweeps", "1")  # one sweep: nothing to calibrate from
    assert one["n_passes"] == 1 and one["calibrate_clocks"] is False
    assert "n_passes" not in options()


@pytest.mark.parametrize("cpus", [1, 2])
def test_cli_jobs_default_to_the_available_ones(monkeypatch, cpus):
    from flowtrack import cli

    monkeypatch.setattr(cli, "available_jobs", lambda n_detections: cpus)
    args = ["solve", "d.csv", "--layout", "s.csv", "-o", "o"]
    assert cli._solve_options(cli.build_parser().parse_args(args))["n_jobs"] == cpus
    given = cli.build_parser().parse_args([*args, "--jobs", "1"])
    assert cli._solve_options(given)["n_jobs"] == 1


def test_available_jobs_follows_the_cpus(monkeypatch):
    """Two processes on Linux where this one may use two CPUs and fork, else one."""
    import multiprocessing

    from flowtrack import windows

    monkeypatch.setattr(windows.sys, "platform", "linux")
    monkeypatch.setattr(windows.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["fork", "spawn"])
    assert available_jobs() == 2
    monkeypatch.setattr(windows.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert available_jobs() == 1
    monkeypatch.setattr(windows.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    assert available_jobs() == 1
    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["fork", "spawn"])
    monkeypatch.setattr(windows, "memory_available", lambda: 2.0**30)  # 1 GiB free
    assert available_jobs(100_000) == 2
    assert available_jobs(1_000_000) == 1  # a second job would not fit
    monkeypatch.setattr(windows.sys, "platform", "darwin")  # fork there may crash
    assert available_jobs() == 1


@pytest.mark.parametrize(
    "files, expected",
    [
        ({"/proc/meminfo": "MemTotal: 8000 kB\nMemAvailable: 4000 kB\n"}, 4000 * 1024.0),
        (  # a container's limit leaves less than the host has free
            {
                "/proc/meminfo": "MemAvailable: 4000 kB\n",
                "/sys/fs/cgroup/memory.max": "3000000\n",
                "/sys/fs/cgroup/memory.current": "1000000\n",
            },
            2000000.0,
        ),
        ({"/sys/fs/cgroup/memory.max": "max\n", "/sys/fs/cgroup/memory.current": "5\n"}, np.inf),
        ({}, np.inf),
    ],
)
def test_memory_available_reads_meminfo_and_the_cgroup_limit(monkeypatch, files, expected):
    import builtins
    import io as stdio

    from flowtrack import windows

    def fake_open(path, *args, **kwargs):
        if path in files:
            return stdio.StringIO(files[path])
        raise FileNotFoundError(path)

    monkeypatch.setattr(builtins, "open", fake_open)
    assert windows.memory_available() == expected


def test_sweeps_option_sets_the_sweeps_run(scene):
    """``--sweeps 1`` runs one sweep on the sensors' own clocks and calibrates nothing,
    ``--sweeps 2`` the clock sweep and one costed from its tracks (``sweeps_``)."""
    from flowtrack.cli import _solve_options, build_parser

    sensors, _, detections, _ = scene
    for n, kinds in ((1, ["detections"]), (2, ["clocks", "tracks"])):
        argv = ["solve", "d", "--layout", "s", "-o", "o", "--sweeps", str(n), "--window", "6s"]
        args = build_parser().parse_args([*argv, "--overlap", "2s", "--jobs", "1"])
        tracker = WindowedFlowTracker(**_solve_options(args)).fit(detections, sensors)
        assert tracker.sweeps_["kind"].tolist() == kinds
        assert (tracker.sensor_gains_ == 0).all() == (n == 1)
