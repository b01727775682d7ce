"""The multi-commodity LP: feasibility, solver agreement, rounding and its gap, accuracy."""

import json

import numpy as np
import pandas as pd
import pytest
from conftest import make_scene

from flowtrack import io, solve
from flowtrack.cli import EXIT_BAD_INPUT, EXIT_OK, main
from flowtrack.graph import EdgeKind
from flowtrack.multicommodity import (
    InputTooLarge,
    MultiCommodityTracker,
    fractional_edges,
    round_solution,
)

TOL = 1e-6


@pytest.fixture(scope="module")
def faulty():
    """A two-lane scene with misses, false events, wrong sides and lane changes."""
    sensors, detections, truth = make_scene(1)
    return sensors, detections, truth


@pytest.fixture(scope="module")
def fitted(faulty):
    sensors, detections, _ = faulty
    return {
        solver: MultiCommodityTracker(solver=solver).fit(detections, sensors)
        for solver in ("highs", "clarabel")
    }


def _check_feasible(lp, flow, tol=0.0):
    """Conservation per commodity node, shared detection capacity, bounds."""
    assert np.all(flow >= -tol) and np.all(flow <= lp.upper + tol)
    assert np.abs(lp.conservation @ flow - lp.supply).max(initial=0) <= tol
    assert (lp.capacity @ flow).max(initial=0) <= 1 + tol


@pytest.mark.parametrize("solver", ["highs", "clarabel"])
def test_rounded_flow_is_integral_and_feasible(fitted, solver):
    m = fitted[solver]
    lp, flow = m.lp_, m.flow_
    assert np.array_equal(flow, np.round(flow))
    _check_feasible(lp, flow)
    _check_feasible(lp, m.lp_flow_, tol=1e-6)
    # Every tracked commodity carries exactly one unit, on a path or its bypass.
    out_of_source = lp.supply[lp.tail] == -1
    units = np.bincount(lp.commodity[out_of_source], weights=flow[out_of_source])
    assert np.all(units[1:] == 1)


def test_each_detection_is_in_at_most_one_commodity(fitted):
    m = fitted["highs"]
    lp = m.lp_
    used = (m.flow_ > 0) & (lp.kind == EdgeKind.DETECTION)
    per_detection = pd.Series(lp.commodity[used]).groupby(lp.tail_det[used]).nunique()
    assert per_detection.max() == 1
    # ... and the labels say the same: a detection on a path is labelled with it.
    tracked = used & (lp.commodity > 0)
    assert np.all(m.labels_[lp.tail_det[tracked]] >= 0)


def test_highs_and_clarabel_give_the_same_bound(fitted):
    highs, clarabel = fitted["highs"].lp_bound_, fitted["clarabel"].lp_bound_
    assert highs < 0
    assert abs(highs - clarabel) <= TOL * abs(highs)


@pytest.mark.parametrize("solver", ["highs", "clarabel"])
def test_rounded_objective_is_above_the_bound_and_the_gap_says_by_how_much(fitted, solver):
    m = fitted[solver]
    assert m.objective_ == pytest.approx(m.lp_.objective(m.flow_))
    assert m.objective_ >= m.lp_bound_ - TOL * abs(m.lp_bound_)
    assert m.gap_ == pytest.approx((m.objective_ - m.lp_bound_) / abs(m.lp_bound_))
    assert m.fractional_["edges"] == int(fractional_edges(m.lp_flow_).sum())


def test_rounding_repairs_a_fractional_point(fitted):
    m = fitted["highs"]
    lp = m.lp_
    # Halfway between the optimum and "no vehicle at all" (every tracked commodity on its
    # bypass, the new-vehicle commodity empty): feasible, and fractional everywhere it moves.
    nothing = np.zeros(lp.n_vars)
    nothing[(lp.kind == EdgeKind.RETURN) & (lp.commodity > 0)] = 1.0
    half = 0.5 * (m.flow_ + nothing)
    _check_feasible(lp, half, tol=1e-9)
    assert fractional_edges(half).sum() > 0
    rounded = round_solution(lp, half, m.graph_)
    assert np.array_equal(rounded, np.round(rounded))
    _check_feasible(lp, rounded)
    assert lp.objective(rounded) >= m.lp_bound_ - TOL * abs(m.lp_bound_)


def test_deterministic(faulty, fitted):
    sensors, detections, _ = faulty
    again = MultiCommodityTracker(solver="highs").fit(detections, sensors)
    first = fitted["highs"]
    assert np.array_equal(again.lp_flow_, first.lp_flow_)
    assert np.array_equal(again.labels_, first.labels_)
    pd.testing.assert_frame_equal(again.result_.assignments, first.result_.assignments)


@pytest.fixture(scope="module")
def clean():
    """One lane, no faults: every vehicle seen at every sensor of its lane."""
    return make_scene(
        3,
        n_lanes=1,
        n_vehicles=15,
        p_miss=0.0,
        n_false=0,
        p_side_error=0.0,
        lane_change_fraction=0.0,
    )


@pytest.mark.parametrize("solver", ["highs", "clarabel"])
def test_fault_free_single_lane_is_integral_and_perfect(clean, solver):
    sensors, detections, truth = clean
    m = MultiCommodityTracker(solver=solver).fit(detections, sensors)
    assert m.fractional_["edges"] == 0
    assert m.gap_ == pytest.approx(0.0, abs=TOL)
    assert m.commodities_["tracked"] == 15
    pairs = pd.DataFrame({"vehicle": truth, "track": m.labels_})
    assert (pairs["track"] >= 0).all()
    # One track per vehicle and one vehicle per track.
    assert pairs.groupby("vehicle")["track"].nunique().eq(1).all()
    assert pairs.groupby("track")["vehicle"].nunique().eq(1).all()
    assert pairs["track"].nunique() == 15
    assert len(m.result_.tracks) == 15


def test_refuses_large_inputs_and_unknown_solvers(faulty):
    sensors, detections, _ = faulty
    with pytest.raises(InputTooLarge, match="at most 10 detections"):
        MultiCommodityTracker(max_detections=10).fit(detections, sensors)
    with pytest.raises(ValueError, match="unknown LP solver 'ortools'"):
        MultiCommodityTracker(solver="ortools").fit(detections, sensors)


def test_empty_input(faulty):
    sensors, detections, _ = faulty
    m = MultiCommodityTracker().fit(detections.iloc[:0], sensors)
    assert m.result_.tracks.empty and m.lp_bound_ == 0 and m.gap_ == 0


def test_registered_and_reachable_from_the_cli(faulty, tmp_path, capsys):
    sensors, detections, _ = faulty
    assert solve.METHODS["lp"].load() is MultiCommodityTracker
    sensors.to_csv(tmp_path / "sensors.csv", index=False)
    detections.to_csv(tmp_path / "detections.csv", index=False)
    args = ["solve", str(tmp_path / "detections.csv"), "--layout", str(tmp_path / "sensors.csv")]
    out = tmp_path / "out"
    code = main([*args, "-o", str(out), "--method", "lp", "--solver", "clarabel", "--json"])
    assert code == EXIT_OK
    assert json.loads(capsys.readouterr().out)["vehicles"] > 0
    result = io.read_result(out, detections["det_id"].to_numpy())
    direct = MultiCommodityTracker(solver="clarabel").fit(
        io.read_detections(tmp_path / "detections.csv", io.read_sensors(tmp_path / "sensors.csv")),
        io.read_sensors(tmp_path / "sensors.csv"),
    )
    pd.testing.assert_frame_equal(
        result.assignments.fillna(""), direct.result_.assignments.fillna(""), check_dtype=False
    )
    bad = tmp_path / "bad"
    assert main([*args, "-o", str(bad), "--method", "lp", "--solver", "ortools"]) == EXIT_BAD_INPUT
    assert "--method lp takes highs or clarabel" in capsys.readouterr().err
    assert not bad.exists()
