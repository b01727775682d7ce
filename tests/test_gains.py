"""Per-sensor strength gains estimated from tracks (flowtrack.gains)."""

import numpy as np
import pandas as pd
import pytest
from conftest import two_minutes_free

from flowtrack import gains
from flowtrack.flow import FlowTracker
from flowtrack.km import KMTracker
from flowtrack.layout import Layout
from flowtrack.windows import WindowedFlowTracker


@pytest.fixture(scope="module")
def even_sensors():
    """Two minutes of free traffic on 300 m with every sensor's gain 1."""
    sim = two_minutes_free(sensor_gain_sigma=0.0)
    return sim.detections, Layout.from_frame(sim.sensors)


def _scaled(detections, layout, log_gain):
    """The detections with each sensor's strengths multiplied by ``exp(log_gain[sensor])``."""
    sensor = layout.index_of(detections["sensor_id"].to_numpy())
    out = detections.copy()
    out["strength_nT"] = out["strength_nT"].to_numpy() * np.exp(log_gain[sensor])
    return out


def test_one_strong_sensor_is_found_and_removed(even_sensors):
    detections, layout = even_sensors
    strong = int(np.flatnonzero(layout.line == 1)[6])
    log_gain = np.zeros(layout.n_sensors)
    log_gain[strong] = 0.3
    tracker = FlowTracker().fit(_scaled(detections, layout, log_gain), layout)
    found = tracker.sensor_gains_
    assert found[strong] == pytest.approx(0.3, abs=0.03)
    assert np.abs(np.delete(found, strong)).max() < 0.05
    # The features the later passes read are corrected by the estimate.
    raw = FlowTracker(calibrate_gains=False).fit(_scaled(detections, layout, log_gain), layout)
    at = tracker.features_["sensor"].to_numpy() == strong
    moved = raw.features_["log_strength"].to_numpy() - tracker.features_["log_strength"].to_numpy()
    assert np.allclose(moved[at], found[strong])


def test_gains_drawn_like_the_simulators_are_recovered(even_sensors):
    detections, layout = even_sensors
    log_gain = 0.1 * np.random.default_rng(0).standard_normal(layout.n_sensors)
    found = FlowTracker().fit(_scaled(detections, layout, log_gain), layout).sensor_gains_
    # Only gains relative to the road are identifiable: compare around the median.
    error = found - (log_gain - np.median(log_gain))
    # Two minutes leave ~0.03 of noise (rms 0.028 and correlation 0.95 here) on a 0.1 spread.
    assert np.sqrt(np.mean(error**2)) < 0.04
    assert np.corrcoef(found, log_gain)[0, 1] > 0.9


def test_every_tracker_that_calibrates_clocks_calibrates_gains(even_sensors):
    detections, layout = even_sensors
    strong = int(np.flatnonzero(layout.line == 0)[4])
    log_gain = np.zeros(layout.n_sensors)
    log_gain[strong] = -0.3
    scaled = _scaled(detections, layout, log_gain)
    for tracker in (WindowedFlowTracker(), KMTracker(calibrate_clocks=True)):
        found = tracker.fit(scaled, layout).sensor_gains_
        assert found[strong] == pytest.approx(-0.3, abs=0.05), type(tracker).__name__
    # Off: no estimate, and the features keep their strengths.
    for tracker in (
        FlowTracker(calibrate_gains=False),
        WindowedFlowTracker(calibrate_gains=False),
        FlowTracker(calibrate_clocks=False),
        KMTracker(),
    ):
        tracker.fit(scaled, layout)
        assert not tracker.sensor_gains_.any(), type(tracker).__name__


def _frame(sensor, line, log_strength):
    return pd.DataFrame({"sensor": sensor, "line": line, "log_strength": log_strength})


def test_estimate_needs_tracks_and_enough_vehicles_per_sensor():
    # 12 tracks over sensors 0-3 on one line; sensor 4 seen by 5 of them only.
    rows = [(k, s) for k in range(12) for s in range(4)] + [(k, 4) for k in range(5)]
    track, sensor = np.array(rows).T
    signature = np.linspace(6.0, 8.0, 12)[track]
    true = np.array([0.0, 0.2, -0.1, 0.05, 0.4])
    features = _frame(sensor, np.zeros(sensor.size, int), signature + true[sensor])
    found = gains.estimate_gains(features, track, 6)
    assert found[4] == 0.0 and found[5] == 0.0  # too few vehicles; no vehicle
    expected = true[:4] - np.median(true[:4])
    assert np.allclose(found[:4], expected, atol=1e-9)
    assert not gains.estimate_gains(features, np.full(sensor.size, -1), 6).any()
    assert not gains.estimate_gains(features.iloc[:0], np.zeros(0, int), 6).any()


def test_a_reference_too_small_once_rare_sensors_are_dropped_is_dropped_too():
    # 12 tracks over sensors 0-3; 6 more pass sensors 0, 1 and 4, which too few tracks see:
    # without sensor 4 their lines hold two detections each, too few to be a reference.
    rows = [(k, s) for k in range(12) for s in range(4)]
    rows += [(k, s) for k in range(12, 18) for s in (0, 1, 4)]
    track, sensor = np.array(rows).T
    rng = np.random.default_rng(2)
    level = rng.normal(7.0, 0.35, 18)[track] + np.array([0.0, 0.2, -0.1, 0.05, 0.4])[sensor]
    features = _frame(sensor, np.zeros(sensor.size, int), level + rng.normal(0, 0.3, track.size))
    found = gains.estimate_gains(features, track, 5)
    alone = track < 12
    assert np.array_equal(found, gains.estimate_gains(features[alone], track[alone], 5))
    assert found[4] == 0.0


def test_a_wrong_link_does_not_move_the_estimate():
    rng = np.random.default_rng(1)
    n_tracks, n_sensors = 40, 10
    track = np.repeat(np.arange(n_tracks), n_sensors)
    sensor = np.tile(np.arange(n_sensors), n_tracks)
    true = 0.1 * rng.standard_normal(n_sensors)
    signature = rng.normal(7.0, 0.35, n_tracks)
    noise = 0.05 * rng.standard_normal(track.size)
    features = _frame(sensor, np.zeros(track.size, int), signature[track] + true[sensor] + noise)
    clean = gains.estimate_gains(features, track, n_sensors)
    # One track in ten takes another vehicle's detections from its fifth sensor on.
    wrong = track.copy()
    for k in range(0, n_tracks, 10):
        tail = (track == k) & (sensor >= 5)
        wrong[tail] = k + 1
        wrong[(track == k + 1) & (sensor >= 5)] = k
    found = gains.estimate_gains(features, wrong, n_sensors)
    assert np.abs(found - clean).max() < 0.03
    assert np.abs(clean - (true - np.median(true))).max() < 0.04


def test_corrected_features_subtract_each_sensors_gain():
    features = _frame([0, 1, 1, 2], [0, 0, 1, 1], [7.0, 7.5, 6.0, 8.0]).assign(t_on=1.0)
    out = gains.corrected_features(features, np.array([0.1, -0.2, 0.0]))
    assert np.allclose(out["log_strength"], [6.9, 7.7, 6.2, 8.0])
    assert out["t_on"].eq(1.0).all() and features["log_strength"].iloc[0] == 7.0
