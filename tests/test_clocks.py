"""Per-sensor clock offsets estimated from tracks (flowtrack.clocks)."""

import numpy as np
import pandas as pd
import pytest
from conftest import two_minutes_free

from flowtrack import clocks
from flowtrack.flow import FlowTracker
from flowtrack.layout import Layout
from flowtrack.simulate import simulate


@pytest.fixture(scope="module")
def case_with_a_bad_clock():
    """Two minutes of free traffic on 300 m, clocks perfect but one sensor 150 ms ahead."""
    sim = two_minutes_free(clock_sd_s=0.0, clock_outlier_rate=0.0)
    layout = Layout.from_frame(sim.sensors)
    bad = int(np.flatnonzero(layout.line == 1)[6])
    detections = sim.detections.copy()
    at_bad = layout.index_of(detections["sensor_id"].to_numpy()) == bad
    detections.loc[at_bad, ["t_on", "t_off"]] += 0.15
    return detections, layout, bad


def test_an_outlier_clock_is_found_and_removed(case_with_a_bad_clock):
    detections, layout, bad = case_with_a_bad_clock
    tracker = FlowTracker().fit(detections, layout)
    offsets = tracker.clock_offsets_
    assert offsets[bad] == pytest.approx(0.15, abs=0.02)
    others = np.delete(offsets, bad)
    # Two minutes of data leave a few tens of ms of noise on the others, well below 150 ms.
    assert np.abs(others).max() < 0.07
    assert np.median(np.abs(others)) < 0.02
    # The result's times are corrected: the bad sensor's detections moved back.
    at_bad = tracker.features_["sensor"].to_numpy() == bad
    shift = detections["t_on"].to_numpy()[at_bad] - tracker.features_["t_on"].to_numpy()[at_bad]
    np.testing.assert_allclose(shift, offsets[bad])


def test_no_tracks_no_offsets(case_with_a_bad_clock):
    detections, layout, _ = case_with_a_bad_clock
    tracker = FlowTracker(n_passes=1, calibrate_clocks=False).fit(detections, layout)
    offsets = clocks.estimate_offsets(
        tracker.features_, np.full(len(detections), -1), layout.n_sensors
    )
    assert not offsets.any()
    assert not tracker.clock_offsets_.any()


def test_the_interpolation_follows_the_times_at_a_tied_position():
    # One track: two detections at x = 10 m (two sensors at one position). The detection at
    # 20 m is interpolated from the later of the two, whichever it is in these times: the
    # neighbours are found once, the ties ordered by each iteration's times.
    features = pd.DataFrame({"sensor": [0, 1, 2, 3, 4], "x_m": [0.0, 10.0, 10.0, 20.0, 30.0]})
    near = clocks._neighbours(features, np.zeros(5, dtype=np.int64))
    sensor = features["sensor"].to_numpy()
    for t_tied in ([1.0, 1.2], [1.2, 1.0]):
        t = np.array([0.0, *t_tied, 2.2, 3.0])
        res = clocks._residuals(near, sensor, t).set_index("row")
        later = 1.2
        assert res.loc[3, "residual"] == pytest.approx(2.2 - (later + 0.5 * (3.0 - later)))
        assert res.loc[3, "speed_mps"] == pytest.approx(20.0 / (3.0 - later))


def test_km_calibrates_its_clocks_only_when_asked(case_with_a_bad_clock):
    from flowtrack.km import KMTracker

    detections, layout, bad = case_with_a_bad_clock
    assert not KMTracker().fit(detections, layout).clock_offsets_.any()
    offsets = KMTracker(calibrate_clocks=True).fit(detections, layout).clock_offsets_
    assert offsets[bad] == pytest.approx(0.15, abs=0.02)
    assert np.median(np.abs(np.delete(offsets, bad))) < 0.02


@pytest.fixture(scope="module")
def case_with_an_outlier_epoch():
    """Four minutes of free traffic on 300 m, clocks perfect but one sensor 150 ms ahead
    between two NTP polls, from 80 s to 170 s."""
    sim = simulate(
        scenario="free",
        duration_s=240.0,
        seed=6,
        road={"length_m": 300.0},
        sensing={"clock_sd_s": 0.0, "clock_outlier_rate": 0.0},
    )
    layout = Layout.from_frame(sim.sensors)
    bad = int(np.flatnonzero(layout.line == 1)[6])
    detections = sim.detections.copy()
    t = detections["t_on"].to_numpy()
    hit = (layout.index_of(detections["sensor_id"].to_numpy()) == bad) & (t >= 80) & (t < 170)
    detections.loc[hit, ["t_on", "t_off"]] += 0.15
    return detections, layout, bad, hit


def test_an_offset_that_moves_is_followed_by_default(case_with_an_outlier_epoch):
    detections, layout, bad, hit = case_with_an_outlier_epoch
    at_bad = layout.index_of(detections["sensor_id"].to_numpy()) == bad
    t = detections["t_on"].to_numpy()
    settled = (np.abs(t - 80) > 15) & (np.abs(t - 170) > 15)  # away from the two resets
    # One offset per sensor: the outlier holds for less than half the recording, so the
    # sensor's median misses it.
    constant = FlowTracker(n_passes=1, clock_memory=None).fit(detections, layout)
    constant = constant.detection_offsets_
    assert np.all(np.abs(constant[hit & settled]) < 0.05)
    moving = FlowTracker(n_passes=1).fit(detections, layout)  # the default memory
    offsets = moving.detection_offsets_
    # Residuals come in steps of half the 66 ms sampling period.
    np.testing.assert_allclose(offsets[hit & settled], 0.15, atol=0.035)
    assert np.all(np.abs(offsets[at_bad & ~hit & settled]) < 0.02)
    # Every other sensor keeps one offset, with a few tens of ms of noise at most.
    sensor = layout.index_of(detections["sensor_id"].to_numpy())
    assert all(np.unique(offsets[sensor == s]).size == 1 for s in np.unique(sensor[~at_bad]))
    assert np.abs(offsets[~at_bad]).max() < 0.07 and np.median(np.abs(offsets[~at_bad])) < 0.02
    # The result's times are the corrected ones.
    shift = t - moving.features_["t_on"].to_numpy()
    np.testing.assert_allclose(shift, offsets)


def test_badly_set_clocks_are_measured_again_from_better_tracks():
    """Every sensor's clock off by 150 ms (s.d.): the clock sweep's tracks break wherever two
    neighbours disagree, so its estimate is poor; the next sweep, on times corrected by it,
    links more and measures the clocks again for the last."""
    from flowtrack import metrics
    from flowtrack.windows import WindowedFlowTracker

    sim = two_minutes_free(clock_sd_s=0.0, clock_outlier_rate=0.0)
    layout = Layout.from_frame(sim.sensors)
    planted = np.random.default_rng(0).normal(0.0, 0.15, layout.n_sensors)
    detections = sim.detections.copy()
    at = layout.index_of(detections["sensor_id"].to_numpy())
    detections[["t_on", "t_off"]] = detections[["t_on", "t_off"]].to_numpy() + planted[at, None]
    idf1 = {}
    for recalibrate in (False, True):
        tracker = WindowedFlowTracker(recalibrate=recalibrate).fit(detections, layout)
        idf1[recalibrate] = metrics.evaluate(
            tracker.result_, sim.truth, sensors=sim.sensors, detections=detections
        ).idf1
    # 0.923 estimated once, 0.977 measured again (identity errors down by 70 %).
    assert idf1[True] > 0.96
    assert 1.0 - idf1[True] < 0.5 * (1.0 - idf1[False])
