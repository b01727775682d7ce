import dataclasses

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flowtrack.layout import Layout
from flowtrack.sensing import LayoutConfig, SensingConfig, build_layout, detect, peak_field

IDEAL = SensingConfig().ideal()


def test_layout_has_every_line_and_spacing():
    s = build_layout(2, 3.5, 0.0, 300.0, LayoutConfig(spacing_m=15.0, placement_sd_m=0.0))
    assert sorted(s["line"].unique()) == [0, 1, 2]
    assert np.allclose(np.diff(s[s["line"] == 1]["x_m"]), 15.0)
    assert set(s["y_m"]) == {0.0, 3.5, 7.0}
    staggered = build_layout(2, 3.5, 0.0, 300.0, LayoutConfig(stagger_m=5.0, placement_sd_m=0))
    assert staggered[staggered["line"] == 1]["x_m"].iloc[0] == 5.0
    assert staggered[staggered["line"] == 2]["x_m"].iloc[0] == 0.0
    assert s["sensor_id"].is_unique


def straight_vehicles(speeds, lanes, lengths, starts, dt=0.1, t_end=40.0):
    """Constant-speed vehicles on lane centres: trajectories and vehicles frames."""
    t = np.arange(0.0, t_end + 1e-9, dt)
    rows = []
    for i, (v, lane, start) in enumerate(zip(speeds, lanes, starts, strict=True)):
        rows.append(
            pd.DataFrame(
                {
                    "vehicle_id": i,
                    "t": t,
                    "x_m": start + v * t,
                    "y_m": (lane + 0.5) * 3.5,
                    "lane": lane,
                    "speed_mps": v,
                }
            )
        )
    vehicles = pd.DataFrame(
        {
            "vehicle_id": np.arange(len(speeds)),
            "vtype": ["truck" if x > 10 else "car" for x in lengths],
            "length_m": lengths,
        }
    )
    return pd.concat(rows, ignore_index=True), vehicles


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(2.0, 35.0), st.integers(0, 1), st.floats(3.5, 18.0), st.floats(-200, -20)
        ),
        min_size=1,
        max_size=4,
    )
)
def test_ideal_sensors_see_each_vehicle_once_per_near_sensor_at_the_right_times(cars):
    speeds, lanes, lengths, starts = (np.array(c) for c in zip(*cars, strict=True))
    # Vehicles may overlap (no car-following here); unmerged events keep them apart.
    tr, vehicles = straight_vehicles(speeds, lanes, lengths, starts)
    sensors = build_layout(2, 3.5, 0.0, 120.0, LayoutConfig(placement_sd_m=0.0))
    cfg = dataclasses.replace(IDEAL, merge_prob_same_side=0.0)
    out = detect(tr, vehicles, sensors, cfg, t_from=-1e9, t_to=1e9)
    lay = Layout.from_frame(sensors)
    truth = out.detections.merge(out.truth, on="det_id").merge(sensors, on="sensor_id")
    assert (truth["kind"] == "vehicle").all()
    for i, (v, lane, length, x0) in enumerate(cars):
        mine = truth[truth["vehicle_id"] == i].sort_values("t_on")
        near = (lay.line == lane) | (lay.line == lane + 1)
        x_s = lay.x_m[near]
        t_on = (x_s - 0.5 - x0) / v
        t_off = (x_s + 1.5 + length - x0) / v
        inside = (t_on >= 0) & (t_off <= 40.0)
        assert len(mine) == inside.sum()
        # In passing order along the road, at the trajectory's times.
        assert np.all(np.diff(mine["x_m"].to_numpy()) >= 0)
        expect = pd.DataFrame({"x": x_s[inside], "on": t_on[inside], "off": t_off[inside]})
        got = mine.sort_values(["x_m", "line"])
        expect = expect.sort_values("x", kind="stable")
        assert np.allclose(got["t_on"], np.sort(expect["on"].to_numpy()), atol=1e-6)
        assert np.allclose(got["t_off"], np.sort(expect["off"].to_numpy()), atol=1e-6)
        sides = np.where(got["line"] == lane, 1, -1)
        assert (got["side"].to_numpy() == sides).all()


def test_far_side_sees_heavy_vehicles_sometimes_and_cars_almost_never(free_traffic):
    sensors = build_layout(2, 3.5, 0.0, 400.0)
    cfg = SensingConfig(
        miss_rate=0.0,
        split_rate=0.0,
        merge_prob_same_side=0.0,
        merge_prob_opposite=0.0,
        batch_loss_rate=0.0,
        false_rate_per_h=0.0,
    )
    out = run(free_traffic, sensors, cfg)
    kinds = out.truth.merge(free_traffic.vehicles, on="vehicle_id")
    far_passes = out.passes[~out.passes["near"]].merge(free_traffic.vehicles, on="vehicle_id")
    for group, lo, hi in ((("bus", "truck"), 0.05, 0.5), (("car",), 0.0, 0.01)):
        n_far = kinds[(kinds["kind"] == "far_lane") & kinds["vtype"].isin(group)].shape[0]
        n_pass = far_passes[far_passes["vtype"].isin(group)].shape[0]
        assert n_pass > 200
        assert lo <= n_far / n_pass <= hi


def test_strength_falls_off_and_heavier_is_stronger():
    near = peak_field(np.array([1.75]), np.array([4.5]), np.array([2]), 0.5, 6.0)
    far = peak_field(np.array([5.25]), np.array([4.5]), np.array([2]), 0.5, 6.0)
    very_far = peak_field(np.array([30.0]), np.array([4.5]), np.array([2]), 0.5, 6.0)
    far2 = peak_field(np.array([60.0]), np.array([4.5]), np.array([2]), 0.5, 6.0)
    assert near > far > very_far
    assert very_far / far2 == pytest.approx(8.0, rel=0.1)  # 1/r³ far away


@pytest.fixture(scope="module")
def sensors400():
    return build_layout(2, 3.5, 0.0, 400.0)


def run(traffic, sensors, cfg):
    return detect(traffic.trajectories, traffic.vehicles, sensors, cfg, t_to=600.0)


def one_fault(**values):
    return dataclasses.replace(IDEAL, **values)


def test_miss_rate_matches(free_traffic, sensors400):
    out = run(free_traffic, sensors400, one_fault(miss_rate=0.05))
    n_near = int(out.passes["near"].sum())
    seen = int((out.truth["kind"] == "vehicle").sum())
    miss = 1 - seen / n_near
    sd = np.sqrt(0.05 * 0.95 / n_near)
    assert abs(miss - 0.05) < 4 * sd + 0.002


def test_false_rate_matches(free_traffic, sensors400):
    out = run(free_traffic, sensors400, one_fault(false_rate_per_h=20.0))
    expected = 20.0 * len(sensors400) * 600.0 / 3600.0
    n_false = int((out.truth["kind"] == "false").sum())
    assert abs(n_false - expected) < 4 * np.sqrt(expected)
    assert out.truth.loc[out.truth["kind"] == "false", "vehicle_id"].isna().all()


def test_split_rate_matches(free_traffic, sensors400):
    cfg = one_fault(split_rate=0.3)
    out = run(free_traffic, sensors400, cfg)
    long_ids = free_traffic.vehicles.loc[free_traffic.vehicles["length_m"] >= 10, "vehicle_id"]
    passes = out.passes[out.passes["near"] & out.passes["vehicle_id"].isin(long_ids)]
    n_split = int((out.truth["kind"] == "split").sum()) / 2
    rate = n_split / len(passes)
    assert abs(rate - 0.3) < 4 * np.sqrt(0.3 * 0.7 / len(passes))
    det = out.detections.merge(out.truth, on="det_id")
    pieces = det[det["kind"] == "split"].sort_values(["vehicle_id", "sensor_id", "t_on"])
    first, second = pieces.iloc[0::2], pieces.iloc[1::2]
    assert (second["t_on"].to_numpy() >= first["t_off"].to_numpy()).all()


def test_side_error_rate_matches(free_traffic, sensors400):
    cfg = one_fault(side_error_rate=0.1)
    out = run(free_traffic, sensors400, cfg)
    det = out.detections.merge(out.truth, on="det_id")
    passes = out.passes.rename(columns={"t_on": "true_on"})
    det = det.merge(passes, on=["vehicle_id", "sensor_id"])
    det = det[np.isclose(det["t_on"], det["true_on"])]
    wrong = (det["side"] != np.sign(det["dy_m"])).mean()
    assert abs(wrong - 0.1) < 4 * np.sqrt(0.09 / len(det))


def test_batch_loss_and_clock_offsets(free_traffic, sensors400):
    base = run(free_traffic, sensors400, IDEAL)
    lossy = run(free_traffic, sensors400, one_fault(batch_loss_rate=0.05))
    lost = 1 - len(lossy.detections) / len(base.detections)
    n_batches = len(sensors400) * 20
    assert abs(lost - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n_batches) + 0.005
    clock = run(free_traffic, sensors400, one_fault(clock_sd_s=0.01, clock_outlier_rate=0.0))
    a = base.detections.merge(base.truth).sort_values(["sensor_id", "vehicle_id"])
    b = clock.detections.merge(clock.truth).sort_values(["sensor_id", "vehicle_id"])
    m = a.merge(b, on=["sensor_id", "vehicle_id"], suffixes=("", "_c"))
    offset = m["t_on_c"] - m["t_on"]
    assert np.allclose(m["t_off_c"] - m["t_off"], offset)
    assert 0.007 < offset.std() < 0.013
    assert offset.abs().max() < 0.06


def test_quantisation_rounds_up_to_the_sampling_grid(free_traffic, sensors400):
    base = run(free_traffic, sensors400, IDEAL)
    q = run(free_traffic, sensors400, one_fault(sample_period_s=0.066))
    m = base.detections.merge(base.truth).merge(
        q.detections.merge(q.truth), on=["sensor_id", "vehicle_id"], suffixes=("", "_q")
    )
    delay = m["t_on_q"] - m["t_on"]
    assert delay.min() >= -1e-9 and delay.max() <= 0.066 + 1e-9


def test_merging_overlapping_events(free_traffic, sensors400):
    out = run(
        free_traffic, sensors400, one_fault(merge_prob_opposite=1.0, merge_prob_same_side=1.0)
    )
    det = out.detections.merge(out.truth, on="det_id").sort_values(["sensor_id", "t_on"])
    # No two reports at one sensor overlap in time once everything overlapping is merged.
    nxt = det.groupby("sensor_id")["t_on"].shift(-1)
    assert (nxt.dropna() > det.loc[nxt.notna(), "t_off"]).all()
    assert (det["kind"] == "merged").sum() > 0


def test_switching_one_fault_off_keeps_the_others(free_traffic, sensors400):
    a = run(free_traffic, sensors400, SensingConfig(false_rate_per_h=0.0))
    b = run(free_traffic, sensors400, SensingConfig(false_rate_per_h=0.0, split_rate=0.0))
    keep = a.truth["kind"].isin(["vehicle", "far_lane"]).to_numpy()
    ka = a.detections[keep].merge(a.truth[keep])[["sensor_id", "vehicle_id", "t_on", "side"]]
    kb = b.detections.merge(b.truth)
    kb = kb[kb["kind"].isin(["vehicle", "far_lane"])][["sensor_id", "vehicle_id", "t_on", "side"]]
    common = ka.merge(kb, on=["sensor_id", "vehicle_id"], suffixes=("", "_b"))
    assert len(common) >= 0.98 * len(ka)
    assert np.allclose(common["t_on"], common["t_on_b"])
    assert (common["side"] == common["side_b"]).all()


def test_clock_offsets_hold_between_polls_with_outliers(free_traffic, sensors400):
    base = run(free_traffic, sensors400, IDEAL)
    clock = run(free_traffic, sensors400, one_fault(clock_sd_s=0.001, clock_outlier_rate=0.2))
    m = base.detections.merge(base.truth).merge(
        clock.detections.merge(clock.truth), on=["sensor_id", "vehicle_id"], suffixes=("", "_c")
    )
    m["offset"] = (m["t_on_c"] - m["t_on"]).round(6)
    outliers = (m["offset"].abs() >= 0.05).mean()
    assert 0.1 < outliers < 0.3
    assert m["offset"].abs().max() <= 0.2 + 1e-6
    # 600 s hold at most 600/64 + 1 polls: few distinct offsets per sensor.
    distinct = m.groupby("sensor_id")["offset"].nunique()
    assert distinct.max() <= 11


def test_ideal_sensors_on_simulated_traffic_match_each_trajectory(free_traffic, sensors400):
    cfg = dataclasses.replace(IDEAL, merge_prob_same_side=0.0)
    out = run(free_traffic, sensors400, cfg)
    det = out.detections.merge(out.truth).merge(sensors400, on="sensor_id")
    assert (det["kind"] == "vehicle").all()
    tr = free_traffic.trajectories
    length = free_traffic.vehicles.set_index("vehicle_id")["length_m"]
    checked = 0
    for vid in free_traffic.vehicles["vehicle_id"].to_numpy()[::7]:
        one = tr[tr["vehicle_id"] == vid]
        t, x = one["t"].to_numpy(), one["x_m"].to_numpy()
        xs = sensors400["x_m"].to_numpy()
        on = np.interp(xs - 0.5, x, t, left=np.nan, right=np.nan)
        off = np.interp(xs + 1.5 + length[vid], x, t, left=np.nan, right=np.nan)
        mid = np.interp(xs + 0.5 * length[vid], x, t, left=np.nan, right=np.nan)
        lane = one["lane"].to_numpy()[np.clip(np.searchsorted(t, mid - 0.05), 0, len(t) - 1)]
        line = sensors400["line"].to_numpy()
        near = ((line == lane) | (line == lane + 1)) & (on >= 0) & (off <= 600)
        near &= np.isfinite(on) & np.isfinite(off)
        mine = det[det["vehicle_id"] == vid].sort_values("t_on")
        expect = np.sort(on[near])
        assert len(mine) == near.sum()
        assert np.allclose(mine["t_on"].to_numpy(), expect, atol=1e-6)
        assert np.allclose(np.sort(mine["t_off"].to_numpy()), np.sort(off[near]), atol=1e-6)
        # Passing order: along the road.
        assert np.all(np.diff(mine.sort_values("t_on")["x_m"].to_numpy()) >= 0)
        checked += len(mine)
    assert checked > 1000
