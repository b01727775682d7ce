import dataclasses

import numpy as np
import pandas as pd
import pytest

from flowtrack.traffic import Closure, Road, TrafficConfig, idm_acceleration, simulate_traffic


def overlaps(traffic):
    """Pairs of vehicles whose bodies overlap at some time step (length × width boxes)."""
    tr = traffic.trajectories.merge(traffic.vehicles[["vehicle_id", "length_m", "width_m"]])
    tr = tr.sort_values(["t", "x_m"], kind="stable")
    t = tr["t"].to_numpy()
    x = tr["x_m"].to_numpy()
    y = tr["y_m"].to_numpy()
    length = tr["length_m"].to_numpy()
    width = tr["width_m"].to_numpy()
    bad = 0
    for k in range(1, 12):  # the next k vehicles ahead in x at the same time step
        a, b = np.arange(t.size - k), np.arange(k, t.size)
        same_t = np.isclose(t[a], t[b])
        longitudinal = x[b] - length[b] < x[a]
        lateral = np.abs(y[a] - y[b]) < 0.5 * (width[a] + width[b])
        bad += int((same_t & longitudinal & lateral).sum())
    return bad


def test_idm_free_road_and_standstill():
    v0, T, a, b, s0 = 30.0, 1.2, 1.0, 1.5, 2.0
    free = idm_acceleration(np.array([0.0]), np.array([np.inf]), np.array([0.0]), v0, T, a, b, s0)
    assert free[0] == pytest.approx(a)
    at_s0 = idm_acceleration(np.array([0.0]), np.array([s0]), np.array([0.0]), v0, T, a, b, s0)
    assert at_s0[0] == pytest.approx(0.0)


def test_free_flow_has_no_collisions_and_changes_lanes(free_traffic):
    assert overlaps(free_traffic) == 0
    lc = free_traffic.lane_changes
    assert len(lc) > 5
    assert lc["duration_s"].between(4.0, 6.0).all()
    tr = free_traffic.trajectories
    assert (tr.groupby("vehicle_id")["x_m"].diff().dropna() >= -1e-9).all()


def test_lane_change_moves_laterally_over_its_duration(free_traffic):
    lcs = free_traffic.lane_changes
    lc = lcs[(lcs["t_start_s"] > 1.0) & (lcs["t_start_s"] < 590.0) & (lcs["x_m"] < 250)].iloc[0]
    tr = free_traffic.trajectories
    one = tr[tr["vehicle_id"] == lc["vehicle_id"]]
    during = one[(one["t"] > lc["t_start_s"]) & (one["t"] < lc["t_start_s"] + lc["duration_s"])]
    y_from = (lc["lane_from"] + 0.5) * 3.5
    y_to = (lc["lane_to"] + 0.5) * 3.5
    assert len(during) >= 35  # 4–6 s at 0.1 s
    step = np.abs(np.diff(during["y_m"]))
    assert step.max() < 0.2  # smooth, no jump across the line
    progress = (during["y_m"] - y_from) / (y_to - y_from)
    assert progress.min() > -0.3 and progress.max() < 1.3
    assert set(during["lane"]) == {lc["lane_from"], lc["lane_to"]}


@pytest.fixture(scope="module")
def stopgo():
    road = Road(2, 3.5, 700.0)
    closure = Closure(lane=0, x_start_m=525, x_end_m=625, t_start_s=30, t_end_s=90, repeat_s=180)
    cfg = TrafficConfig(warmup_s=40.0, closure=closure)
    return simulate_traffic(road, cfg, 300.0, seed=5)


def test_stopgo_stops_restarts_and_is_slow(stopgo):
    tr = stopgo.trajectories
    on_road = tr[(tr["x_m"] >= 0) & (tr["x_m"] <= 700) & (tr["t"] >= 0)]
    assert (on_road["speed_mps"] < 5.0).mean() >= 0.10
    stopped = (tr["speed_mps"] < 0.5).to_numpy()
    same = tr["vehicle_id"].to_numpy()[1:] == tr["vehicle_id"].to_numpy()[:-1]
    restarts = stopped[:-1] & ~stopped[1:] & same
    # Many vehicles stop and then drive on.
    assert pd.Series(tr["vehicle_id"].to_numpy()[1:][restarts]).nunique() >= 20
    assert overlaps(stopgo) == 0


def test_deterministic_and_a_longer_run_starts_like_a_shorter_one(short_road):
    cfg = TrafficConfig(warmup_s=20.0)
    a = simulate_traffic(short_road, cfg, 60.0, seed=3).trajectories
    b = simulate_traffic(short_road, cfg, 60.0, seed=3).trajectories
    c = simulate_traffic(short_road, cfg, 90.0, seed=3).trajectories
    pd.testing.assert_frame_equal(a, b)
    pd.testing.assert_frame_equal(a, c[c["t"] <= 60.0 + 1e-9].reset_index(drop=True))
    d = simulate_traffic(short_road, cfg, 60.0, seed=4).trajectories
    assert not a.equals(d)


def test_demand_is_met_below_capacity(short_road):
    cfg = TrafficConfig(warmup_s=30.0, demand_veh_h_lane=900.0)
    tr = simulate_traffic(short_road, cfg, 300.0, seed=2).trajectories
    span = tr.groupby("vehicle_id")["x_m"].agg(["min", "max"])
    passed = ((span["min"] < 200) & (span["max"] >= 200)).sum()
    flow = passed / 300.0 * 3600.0 / 2
    assert 900 * 0.8 < flow < 900 * 1.2


def test_closure_blocks_its_lane():
    road = Road(2, 3.5, 500.0)
    closure = Closure(lane=0, x_start_m=300, x_end_m=400, t_start_s=0, t_end_s=1e9)
    tr = simulate_traffic(road, TrafficConfig(warmup_s=0.0, closure=closure), 120.0, seed=1)
    t = tr.trajectories
    inside = t[(t["x_m"] > 300.5) & (t["x_m"] < 395) & (t["lane"] == 0) & (t["t"] > 0)]
    # Only a lane-changing vehicle's centre may still be in lane 0 inside the closure.
    assert inside["vehicle_id"].nunique() <= 2
    assert dataclasses.asdict(closure)["lane"] == 0
