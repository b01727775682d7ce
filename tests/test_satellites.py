"""Satellites (flowtrack.satellites): split parts past another event, merged reports."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from flowtrack import satellites, solve
from flowtrack.costs import LinkModel
from flowtrack.flow import FlowTracker

SPACING_M = 15.0
SECTIONS = 10
SPEED_MPS = 25.0
MERGED_AT = 5
"""Cross-section where the car's line-0 reading is swallowed by the truck's far reading."""
TRUCK_NT = 20000.0


def _truck_and_car(car_nT: float):
    """Sensors, detections and each detection's vehicle (0 truck, 1 car) of a truck in lane
    1 and a car in lane 0 beside it, 0.15 s behind. At one cross-section line 0 sees the
    truck (far, 1/3 of its own field) and the car together and reports one event: the
    truck's entry, the later exit, the stronger field and its side."""
    line = np.repeat([0, 1, 2], SECTIONS)
    x = np.tile(np.arange(SECTIONS) * SPACING_M, 3)
    sensors = pd.DataFrame(
        {"sensor_id": [f"s{i:02d}" for i in range(x.size)], "x_m": x, "y_m": 3.5 * line}
    )
    sensors["line"] = line
    rng = np.random.default_rng(0)
    rows = []
    for vehicle, lane, lag, length, field in (
        (0, 1, 0.0, 16.0, TRUCK_NT),
        (1, 0, 0.15, 4.5, car_nT),
    ):
        for s in np.flatnonzero((line == lane) | (line == lane + 1)):
            t_on = lag + x[s] / SPEED_MPS + rng.normal(0, 0.005)
            side = 1 if line[s] == lane else -1
            rows.append(
                [
                    s,
                    t_on,
                    t_on + (length + 2) / SPEED_MPS,
                    field * rng.lognormal(0, 0.05),
                    side,
                    vehicle,
                ]
            )
    frame = pd.DataFrame(rows, columns=["s", "t_on", "t_off", "strength_nT", "side", "vehicle"])
    merged_sensor = MERGED_AT  # line 0's sensor at that cross-section
    car = (frame["s"] == merged_sensor) & (frame["vehicle"] == 1)
    truck_on = float(
        frame.loc[(frame["s"] == SECTIONS + MERGED_AT) & (frame["vehicle"] == 0), "t_on"].iloc[0]
    )
    truck_far = TRUCK_NT * np.exp(LinkModel().far_strength_log_ratio)
    frame.loc[car, "t_on"] = truck_on
    frame.loc[car, "t_off"] = max(float(frame.loc[car, "t_off"].iloc[0]), truck_on + 18 / SPEED_MPS)
    frame.loc[car, "strength_nT"] = max(car_nT, truck_far)
    frame.loc[car, "vehicle"] = 1 if car_nT > truck_far else 0
    frame = frame.sort_values("t_on", kind="stable").reset_index(drop=True)
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i:03d}" for i in range(len(frame))],
            "sensor_id": sensors["sensor_id"].to_numpy()[frame["s"].to_numpy()],
            "t_on": frame["t_on"],
            "t_off": frame["t_off"],
            "strength_nT": frame["strength_nT"],
            "side": frame["side"].astype(np.int8),
        }
    )
    report = int(np.flatnonzero(frame["s"].to_numpy() == merged_sensor)[0])
    return sensors, detections, frame["vehicle"].to_numpy(), report


@pytest.mark.parametrize("method", ["flow", "lp"])
@pytest.mark.parametrize("car_nT, owner", [(15000.0, 1), (3000.0, 0)])
def test_a_merged_report_joins_its_stronger_member(car_nT, owner, method):
    # Both trackers attach satellites through flow.absorb_satellites ("flow" is windowed).
    sensors, detections, vehicle, report = _truck_and_car(car_nT)
    tracker = solve.tracker(method, calibrate_clocks=False).fit(detections, sensors)
    labels = tracker.labels_
    tracks = [
        np.unique(labels[(vehicle == v) & (np.arange(vehicle.size) != report)]) for v in (0, 1)
    ]
    assert [t.size for t in tracks] == [1, 1]  # both vehicles tracked whole
    assert tracker.satellite_[report]
    assert labels[report] == tracks[owner][0]


def test_a_split_part_is_found_past_the_other_lanes_event():
    # An inner line's sensor: a truck's two parts (side -1) with a car of the other lane
    # (side +1) passing between them.
    features = pd.DataFrame(
        {
            "sensor": [0, 0, 0],
            "t_on": [0.0, 0.30, 0.46],
            "t_off": [0.40, 0.56, 0.90],
            "side": [-1, 1, -1],
            "log_strength": [9.2, 8.0, 9.2],
        }
    )
    found = satellites.split_candidates(LinkModel(), features)
    pairs = set(zip(found["host"], found["satellite"], strict=True))
    assert (0, 2) in pairs
    # The first part's occupancy read as the whole event runs to the second part's end.
    joined, _ = satellites.split_occupancy(LinkModel(), features)
    assert joined[0] == pytest.approx(0.90)


def test_a_lone_vehicle_keeps_its_split_part():
    # Its second part at one sensor comes 0.6 s after the first: no other track's chain
    # detection is near it, and the search for a stronger member finds nothing at all.
    line = np.repeat([0, 1, 2], SECTIONS)
    x = np.tile(np.arange(SECTIONS) * SPACING_M, 3)
    sensors = pd.DataFrame(
        {"sensor_id": [f"s{i:02d}" for i in range(x.size)], "x_m": x, "y_m": 3.5 * line}
    )
    rows = []
    for s in np.flatnonzero(line <= 1):  # lane 0
        t_on, side = x[s] / SPEED_MPS, 1 if line[s] == 0 else -1
        parts = [(t_on, t_on + 0.3), (t_on + 0.9, t_on + 1.2)] if s == 5 else [(t_on, t_on + 0.72)]
        rows += [[f"s{s:02d}", on, off, 20000.0, side] for on, off in parts]
    detections = pd.DataFrame(rows, columns=["sensor_id", "t_on", "t_off", "strength_nT", "side"])
    detections = detections.sort_values("t_on", kind="stable").reset_index(drop=True)
    detections.insert(0, "det_id", [f"d{i:02d}" for i in range(len(detections))])
    tracker = FlowTracker(calibrate_clocks=False).fit(detections, sensors)
    assert (tracker.labels_ == 0).all()
    assert tracker.satellite_.sum() == 1


def test_split_candidates_come_once_by_host_then_satellite():
    # At sensor 0: A, then C on the other side, then B on A's side. A's next detection at the
    # sensor is C, its next on its side B; without C, B is both, and still one pair.
    features = pd.DataFrame(
        {
            "sensor": [0, 0, 0, 1],
            "t_on": [0.0, 0.6, 0.55, 0.0],
            "t_off": [0.5, 1.0, 0.9, 0.5],
            "side": [1, 1, -1, 1],
            "log_strength": [5.0, 5.0, 5.0, 5.0],
        }
    )
    pairs = satellites.split_candidates(LinkModel(), features)
    assert list(zip(pairs["host"], pairs["satellite"], strict=True)) == [(0, 1), (0, 2)]
    without_c = features.drop(index=2).reset_index(drop=True)
    pairs = satellites.split_candidates(LinkModel(), without_c)
    assert list(zip(pairs["host"], pairs["satellite"], strict=True)) == [(0, 1)]
