"""``survey``: a hand-made road with a dead sensor, a chattering one and an offset clock."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from flowtrack import diagnostics
from flowtrack.layout import assign_lines

N_PER_LINE, SPACING_M, DURATION_S = 20, 15.0, 1200.0


def road(
    *,
    seed=0,
    n_vehicles=500,
    dead=("s0_07",),
    chatter=("s2_12",),
    offsets=None,
    stagger_m=0.0,
):
    """Two lanes, three lines of sensors; vehicles at constant speeds, seen by both lines.

    ``offsets`` maps sensor ids to clock offsets (s); ``chatter`` sensors also fire four
    times their true count of false events; ``dead`` sensors report nothing.
    """
    offsets = {"s1_10": 0.150} if offsets is None else offsets
    rng = np.random.default_rng(seed)
    line = np.repeat(np.arange(3), N_PER_LINE)
    x = np.tile(np.arange(N_PER_LINE) * SPACING_M, 3) + np.where(line == 1, stagger_m, 0.0)
    ids = np.array([f"s{j}_{i:02d}" for j in range(3) for i in range(N_PER_LINE)], dtype=object)
    sensors = pd.DataFrame({"sensor_id": ids, "x_m": x, "y_m": line * 3.5})
    sensors["line"] = assign_lines(sensors["y_m"].to_numpy())

    t0 = rng.uniform(0, DURATION_S, n_vehicles)
    speed = rng.normal(25.0, 2.0, n_vehicles)
    lane = rng.integers(0, 2, n_vehicles)
    # Every vehicle × the sensors of the two lines bounding its lane.
    seen = (line[None, :] == lane[:, None]) | (line[None, :] == lane[:, None] + 1)
    v, s = np.nonzero(seen)
    offset = pd.Series(offsets, dtype=float).reindex(ids).fillna(0.0).to_numpy()
    t_on = t0[v] + x[s] / speed[v] + rng.normal(0, 0.005, v.size) + offset[s]
    side = np.where(line[s] == lane[v], 1, -1)
    keep = ~np.isin(ids[s], dead)
    s, t_on, side, v = s[keep], t_on[keep], side[keep], v[keep]
    t_off = t_on + 6.5 / speed[v]
    for sid in chatter:
        j = int(np.flatnonzero(ids == sid)[0])
        n_false = 4 * int((s == j).sum())
        t = rng.uniform(0, DURATION_S, n_false)
        s = np.concatenate([s, np.full(n_false, j)])
        t_on, t_off = np.concatenate([t_on, t]), np.concatenate([t_off, t + 0.2])
        side = np.concatenate([side, rng.choice([-1, 1], n_false)])
    order = np.argsort(t_on, kind="stable")
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i}" for i in range(order.size)],
            "sensor_id": ids[s[order]],
            "t_on": t_on[order],
            "t_off": t_off[order],
            "strength_nT": 50.0,
            "side": side[order],
        }
    )
    return detections, sensors


@pytest.fixture(scope="module")
def faulty():
    detections, sensors = road()
    return detections, sensors, diagnostics.survey(detections, sensors)


def test_counts_lines_and_span(faulty):
    detections, sensors, s = faulty
    assert (s.n_sensors, s.n_lines, s.n_lanes, s.n_detections) == (60, 3, 2, len(detections))
    expected = detections["sensor_id"].value_counts().reindex(sensors["sensor_id"]).fillna(0)
    assert s.sensors["n_detections"].tolist() == expected.astype(int).tolist()
    assert s.t_first == detections["t_on"].min()
    assert s.t_last == detections["t_off"].max()
    assert s.span_s == pytest.approx(s.t_last - s.t_first)
    per_h = s.lines.set_index("line")["per_h"]
    assert per_h[1] == pytest.approx(
        (detections["sensor_id"].str.startswith("s1_")).sum() / (s.span_s / 3600)
    )
    assert s.lines["n_sensors"].tolist() == [20, 20, 20]
    assert s.silent == ["s0_07"]


def test_flags_exactly_the_three_faulty_sensors(faulty):
    *_, s = faulty
    bad = s.suspicious.set_index("sensor_id")
    assert sorted(bad.index) == ["s0_07", "s1_10", "s2_12"]
    assert bad.loc["s0_07", "reason"] == "silent count"
    assert bad.loc["s2_12", "reason"] == "high count"
    assert bad.loc["s1_10", "reason"] == "clock offset"
    assert bad.loc["s1_10", "clock_offset_s"] == pytest.approx(0.150, abs=0.01)
    others = s.sensors[~s.sensors["sensor_id"].isin(["s1_10", "s0_07"])]
    assert others["clock_offset_s"].abs().max() < 0.02
    assert np.isnan(s.sensors.set_index("sensor_id").loc["s0_07", "clock_offset_s"])


def test_low_count_is_flagged():
    detections, sensors = road(dead=(), chatter=(), offsets={})
    keep = (detections["sensor_id"] != "s2_04") | (np.arange(len(detections)) % 4 == 0)
    s = diagnostics.survey(detections[keep], sensors)
    assert s.suspicious["sensor_id"].tolist() == ["s2_04"]
    assert s.suspicious["reason"].tolist() == ["low count"]


@pytest.mark.parametrize(
    "offsets",
    [
        {"s0_10": 0.15},  # on an edge line: one co-located partner
        {"s2_05": -0.08},
        {"s1_10": 0.15, "s1_11": 0.15},  # two neighbours on a line: co-located partners tell
    ],
)
def test_offsets_are_located(offsets):
    detections, sensors = road(dead=(), chatter=(), offsets=offsets)
    s = diagnostics.survey(detections, sensors).sensors.set_index("sensor_id")
    assert sorted(s.index[s["clock_flag"]]) == sorted(offsets)
    for sid, o in offsets.items():
        assert s.loc[sid, "clock_offset_s"] == pytest.approx(o, abs=0.01)


def test_offset_found_without_colocated_sensors():
    """Staggered lines: travel-time lags alone locate the offset."""
    detections, sensors = road(dead=(), chatter=(), stagger_m=7.5)
    s = diagnostics.survey(detections, sensors).sensors.set_index("sensor_id")
    assert s.index[s["clock_flag"]].tolist() == ["s1_10"]
    assert s.loc["s1_10", "clock_offset_s"] == pytest.approx(0.15, abs=0.01)


def test_clean_road_has_no_suspicious_sensor():
    detections, sensors = road(dead=(), chatter=(), offsets={})
    s = diagnostics.survey(detections, sensors)
    assert s.suspicious.empty
    assert "suspicious sensors: none" in s.to_text()


def test_no_detections_at_all():
    detections, sensors = road()
    s = diagnostics.survey(detections.iloc[:0], sensors)
    assert s.n_detections == 0 and np.isnan(s.span_s)
    assert len(s.silent) == 60
    assert s.suspicious.empty  # nothing to compare with
    d = s.to_dict()
    assert d["span_s"] is None
    json.dumps(d)


def test_reports(faulty):
    *_, s = faulty
    d = s.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["sensors_without_detections"] == ["s0_07"]
    assert d["detections_per_sensor"]["s0_07"] == 0
    assert [r["sensor_id"] for r in d["suspicious"]] == ["s0_07", "s1_10", "s2_12"]
    assert d["clock_offsets_s"]["s0_07"] is None
    assert [r["line"] for r in d["lines"]] == [0, 1, 2]
    text = s.to_text()
    for words in ("60 sensors on 3 lane lines (2 lanes)", "sensors without detections: s0_07"):
        assert words in text
    assert "s1_10 (line 1, x 150 m): clock offset" in text


def test_strength_out_of_line_is_flagged():
    """A sensor reading 0.4× or 2.5× its neighbours is flagged; the usual spread of gains
    (10 % a sensor, 30 % an event) is not."""
    detections, sensors = road(dead=(), chatter=(), offsets={})
    rng = np.random.default_rng(4)
    ids = sensors["sensor_id"].to_numpy()
    gain = pd.Series(np.exp(0.1 * rng.standard_normal(ids.size)), index=ids)
    gain[["s0_03", "s2_15"]] = [0.4, 2.5]
    event = np.exp(0.3 * rng.standard_normal(len(detections)))
    detections["strength_nT"] = 3000.0 * gain[detections["sensor_id"]].to_numpy() * event
    s = diagnostics.survey(detections, sensors)
    bad = s.suspicious.set_index("sensor_id")
    assert sorted(bad.index) == ["s0_03", "s2_15"]
    assert bad.loc["s0_03", "reason"] == "weak strength"
    assert bad.loc["s2_15", "reason"] == "strong strength"
    assert bad.loc["s0_03", "strength_ratio"] == pytest.approx(0.4, rel=0.15)
    assert "s0_03 (line 0, x 45 m): weak strength" in s.to_text()
    assert s.to_dict()["strength_ratios"]["s2_15"] == pytest.approx(2.5, rel=0.15)
    # Zero or missing strengths are left out of the medians, not read as weak; a sensor
    # with too few strengths is not judged, and does not judge its neighbours.
    detections.loc[detections["sensor_id"] == "s1_05", "strength_nT"] = 0.0
    on = detections.index[detections["sensor_id"] == "s1_08"]
    detections.loc[on[::2], "strength_nT"] = np.nan
    few = detections.index[detections["sensor_id"] == "s1_12"]
    detections.loc[few[10:], "strength_nT"] = np.nan
    detections.loc[few[:10], "strength_nT"] *= 3.0
    s = diagnostics.survey(detections, sensors).sensors.set_index("sensor_id")
    assert np.isnan(s.loc["s1_05", "strength_nT"]) and s.loc["s1_05", "strength_flag"] == ""
    assert np.isfinite(s.loc["s1_08", "strength_nT"]) and s.loc["s1_08", "strength_flag"] == ""
    assert s.loc["s1_12", "strength_flag"] == ""  # 10 readings, under min_expected
    assert (s["strength_flag"] != "").sum() == 2
    with pytest.raises(ValueError, match="strength_ratio"):
        diagnostics.survey(detections, sensors, strength_ratio=1.0)
