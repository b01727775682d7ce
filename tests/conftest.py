"""Shared fixtures and builders: hand-made cases in the data contract (truth and results with
known numbers), one short simulated road reused by the sensing tests, and small synthetic
scenes for the tracker tests: constant-speed vehicles past lane-line sensors.

Deliberately simple (the realistic simulator is ``flowtrack simulate``): enough to give the
graph and the solvers real tracking structure — misses, false events, wrong side readings,
lane changes — with a known truth, in milliseconds.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from flowtrack import io
from flowtrack.layout import Layout
from flowtrack.traffic import Road, TrafficConfig, simulate_traffic


def make_scene(
    seed: int = 0,
    *,
    n_vehicles: int = 20,
    n_lanes: int = 2,
    n_sections: int = 12,
    spacing_m: float = 15.0,
    stagger_m: float = 0.0,
    headway_s: float = 2.0,
    speed_mps: float = 25.0,
    speed_spread: float = 0.1,
    p_miss: float = 0.05,
    n_false: int = 3,
    p_side_error: float = 0.03,
    lane_change_fraction: float = 0.2,
    timing_sd_s: float = 0.01,
) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray]:
    """A scene: (sensors, detections, vehicle of each detection or −1 for a false one).

    Sensors every ``spacing_m`` metres on ``n_lanes + 1`` lines (odd lines shifted by
    ``stagger_m``); vehicles enter lanes in turn every ``headway_s`` seconds; a changing
    vehicle moves one lane over at a random cross-section.
    """
    rng = np.random.default_rng(seed)
    lines = np.arange(n_lanes + 1)
    x = np.arange(n_sections) * spacing_m
    sx = (x[None, :] + stagger_m * (lines[:, None] % 2)).ravel()
    sline = np.repeat(lines, n_sections)
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"s{i:03d}" for i in range(sx.size)],
            "x_m": sx,
            "y_m": sline * 3.5,
            "line": sline,
        }
    )
    rows = []
    for v in range(n_vehicles):
        lane0 = v % n_lanes
        t0 = v * headway_s / n_lanes + rng.uniform(0, 0.3)
        speed = speed_mps * (1 + speed_spread * rng.standard_normal())
        length = rng.choice([4.5, 4.5, 4.5, 12.0])
        strength = np.exp(rng.normal(5.0, 0.7))
        change_at = np.inf
        lane1 = lane0
        if n_lanes > 1 and rng.random() < lane_change_fraction:
            change_at = rng.uniform(spacing_m, x[-1])
            lane1 = lane0 + 1 if lane0 + 1 < n_lanes else lane0 - 1
        for s in range(sx.size):
            lane = lane0 if sx[s] < change_at else lane1
            if sline[s] not in (lane, lane + 1) or rng.random() < p_miss:
                continue
            t_on = t0 + (sx[s] - 0.5) / speed + rng.normal(0, timing_sd_s)
            occ = (length + 2.0) / speed
            side = 1 if sline[s] == lane else -1
            if rng.random() < p_side_error:
                side = -side
            rows.append((s, t_on, t_on + occ, strength * np.exp(rng.normal(0, 0.1)), side, v))
    span = max(r[1] for r in rows) if rows else 1.0
    for _ in range(n_false):
        s = int(rng.integers(sx.size))
        t_on = rng.uniform(0, span)
        rows.append((s, t_on, t_on + rng.uniform(0.1, 0.5), np.exp(rng.normal(4, 1)), 1, -1))
    frame = pd.DataFrame(rows, columns=["s", "t_on", "t_off", "strength_nT", "side", "vehicle"])
    frame = frame.sort_values("t_on", kind="stable").reset_index(drop=True)
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i:05d}" for i in range(len(frame))],
            "sensor_id": sensors["sensor_id"].to_numpy()[frame["s"].to_numpy()],
            "t_on": frame["t_on"].to_numpy(),
            "t_off": frame["t_off"].to_numpy(),
            "strength_nT": frame["strength_nT"].to_numpy(),
            "side": frame["side"].to_numpy().astype(np.int8),
        }
    )
    return sensors, detections, frame["vehicle"].to_numpy()


def two_minutes_free(**sensing):
    """Two minutes of free traffic on 300 m (simulator seed 5) with the sensing options given:
    the clock and gain calibration tests' case, a fault switched off to plant a known one."""
    from flowtrack.simulate import simulate

    return simulate(
        scenario="free", duration_s=120.0, seed=5, road={"length_m": 300.0}, sensing=sensing
    )


@pytest.fixture
def scene():
    """A two-lane scene with faults: (sensors, Layout, detections, truth vehicle)."""
    sensors, detections, truth = make_scene(1)
    return sensors, Layout.from_frame(sensors), detections, truth


@pytest.fixture(scope="session")
def short_road():
    return Road(n_lanes=2, lane_width_m=3.5, length_m=400.0)


@pytest.fixture(scope="session")
def free_traffic(short_road):
    """Ten minutes of free traffic on 400 m of two lanes."""
    return simulate_traffic(short_road, TrafficConfig(warmup_s=40.0), 600.0, seed=11)


def make_truth(
    vehicles: dict[str, list[str]], false: list[str] = (), trajectories=None
) -> io.Truth:
    """Truth with ``vehicles`` (vehicle id → its det ids, kind ``vehicle``) and ``false`` det ids.

    Detection rows are in the order given: each vehicle's detections, then the false ones.
    """
    rows = [(d, v, "vehicle") for v, dets in vehicles.items() for d in dets]
    rows += [(d, "", "false") for d in false]
    detections = pd.DataFrame(rows, columns=["det_id", "vehicle_id", "kind"])
    table = pd.DataFrame(
        {
            "vehicle_id": list(vehicles),
            "vtype": "car",
            "length_m": 4.5,
            "n_det": [len(d) for d in vehicles.values()],
        }
    )
    return io.Truth(detections, table, trajectories)


def make_result(truth: io.Truth, tracks: dict[str, list[str]], trajectories=None) -> io.Result:
    """Result whose tracks hold the given det ids; every other detection is judged false."""
    track_of = {d: k for k, dets in tracks.items() for d in dets}
    det_ids = truth.detections["det_id"]
    assignments = pd.DataFrame(
        {"det_id": det_ids, "track_id": [track_of.get(d, "") for d in det_ids]}
    )
    table = pd.DataFrame(
        {
            "track_id": list(tracks),
            "t_start": 0.0,
            "t_end": 1.0,
            "x_start_m": 0.0,
            "x_end_m": 1.0,
            "n_detections": [len(d) for d in tracks.values()],
            "mean_speed_mps": 10.0,
            "lane_changes": 0,
        },
        columns=io.RESULT_COLUMNS["tracks"],
    )
    if trajectories is None:
        trajectories = pd.DataFrame(
            {
                "track_id": pd.Series(dtype=object),
                "t": pd.Series(dtype=float),
                "x_m": pd.Series(dtype=float),
                "lane": pd.Series(dtype=np.int32),
                "speed_mps": pd.Series(dtype=float),
            }
        )
    return io.Result(assignments, table, trajectories)


def make_event_case(trajectories=None):
    """Five vehicles past four sensors of line 0 (x = 0, 15, 30, 45 m; lane 0 by their side).

    A and B swap tracks at x = 30 m (X: a1 a2 f1 b3 b4, Y: b1 b2 a3 a4) with a false
    detection f1 inside X; C's track breaks at c3 (Z: c1 c2, W: c3 c4) with no switch; D
    and E follow each other in one track V (d1 d2 e1 e2): a switch with no break.
    """
    times = {"a": 1.0, "b": 1.5, "c": 10.0, "d": 20.0, "e": 30.0}
    truth = make_truth(
        {v.upper(): [f"{v}{i}" for i in range(1, 5 if v in "abc" else 3)] for v in times},
        false=["f1"],
        trajectories=trajectories,
    )
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"s{line}{k}" for line in range(3) for k in range(4)],
            "x_m": [15.0 * k for _ in range(3) for k in range(4)],
            "y_m": [3.5 * line for line in range(3) for _ in range(4)],
        }
    )
    det_ids = truth.detections["det_id"].tolist()
    k = [0 if d == "f1" else int(d[1]) - 1 for d in det_ids]
    t_on = [3.2 if d == "f1" else times[d[0]] + k[i] for i, d in enumerate(det_ids)]
    detections = pd.DataFrame(
        {
            "det_id": det_ids,
            "sensor_id": ["s02" if d == "f1" else f"s0{k[i]}" for i, d in enumerate(det_ids)],
            "t_on": t_on,
            "t_off": np.asarray(t_on) + 0.3,
            "strength_nT": 80.0,
            "side": 1,
        }
    )
    result = make_result(
        truth,
        {
            "X": ["a1", "a2", "f1", "b3", "b4"],
            "Y": ["b1", "b2", "a3", "a4"],
            "Z": ["c1", "c2"],
            "W": ["c3", "c4"],
            "V": ["d1", "d2", "e1", "e2"],
        },
    )
    return result, truth, detections, sensors
