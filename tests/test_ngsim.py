"""End to end on real stop-and-go traffic: two minutes of NGSIM I-80 (Coifman & Li 2017)
through the sensor model, tracked by flow and by KM, scored against the trajectories.

Thresholds come from seeds 0–3 of this slice (flow IDF1 0.92–0.96, KM 0.86–0.89, flow
ahead by 0.03–0.09, count errors within 7 % of the vehicles), with margin."""

import os
from pathlib import Path

import pytest

from flowtrack import metrics, solve
from flowtrack.simulate import simulate

SHARED = Path(os.environ.get("FLOWTRACK_SHARED", Path(__file__).resolve().parents[2] / "shared"))
NGSIM_FILE = SHARED / "data/ngsim-i80-coifman-li-2017/trajectories.csv.gz"

pytestmark = pytest.mark.skipif(
    not NGSIM_FILE.exists(),
    reason=f"NGSIM data not found at {NGSIM_FILE} (../shared beside the repository or "
    "$FLOWTRACK_SHARED)",
)


@pytest.fixture(scope="module")
def scored():
    sim = simulate(
        trajectories=str(NGSIM_FILE),
        duration_s=120.0,
        seed=1,
        road={"lane_width_m": 3.7},
        layout={"spacing_m": 15.0},
    )
    out = {}
    for method in ("flow", "km"):
        result = solve.solve(sim.detections, sim.sensors, method=method)
        scores = metrics.evaluate(result, sim.truth, sensors=sim.sensors, detections=sim.detections)
        out[method] = (result, scores)
    return sim, out


def test_the_slice_is_six_lanes_of_congested_traffic(scored):
    sim, _ = scored
    assert sim.sensors["line"].nunique() == 7
    assert (sim.truth.trajectories["speed_mps"] < 5).mean() > 0.05
    assert len(sim.truth.vehicles) > 200


@pytest.mark.parametrize("method", ["flow", "km"])
def test_every_detection_is_assigned_at_most_once(scored, method):
    sim, out = scored
    assignments = out[method][0].assignments
    assert not assignments["det_id"].duplicated().any()
    assert set(assignments["det_id"]) <= set(sim.detections["det_id"])


@pytest.mark.parametrize(("method", "floor"), [("flow", 0.85), ("km", 0.75)])
def test_both_methods_track_most_detections(scored, method, floor):
    _, out = scored
    scores = out[method][1]
    assert scores.idf1 > floor
    assert abs(scores.count_error) <= 0.15 * scores.n_vehicles_min3


def test_flow_is_not_worse_than_km(scored):
    _, out = scored
    assert out["flow"][1].idf1 >= out["km"][1].idf1 - 0.02
