"""Per-sensor strength gains, estimated from tracks and removed from the detections' strengths.

Every magnetometer scales the field it reports by its own gain: its calibration and how deep
and how level it sits in the road (the simulator draws a log-normal gain of spread
``SensingConfig.sensor_gain_sigma`` = 0.1 per sensor, a GUESS). The link model predicts a
target's strength from the track's last reading on the target's line, one sensor back
(:meth:`flowtrack.predictors.TrackPredictor.signature`), so two sensors' gains enter every
strength term. Where the times cannot tell two vehicles apart — a queue, where a vehicle
waits between two sensors for an unknown time — their magnetic signatures must, and the
gains blur them.

Tracks measure the gains, as they measure clock offsets (:mod:`flowtrack.clocks`): along a
track, a vehicle's log strength on one line stays about the same (its signature and its
lateral offset from that line), so at each detection the residual between its log strength
and the median of the track's log strengths on that line is the sensor's log gain relative
to the sensors the track passed. The median over the tracks a sensor saw estimates it;
removing the estimates and measuring again makes them consistent along the road. Only gains
relative to the other sensors of the same line are identifiable (the reference is the
track's own median on that line): a factor common to a whole line stays in the strengths, as
it was before calibration, and the median over all the estimated sensors is removed.

Gains are logs (natural log of the factor by which a sensor scales the field), so they are
dimensionless and subtract from ``log_strength``. Medians keep the estimate robust to the
minority of wrong links in the tracks it is fitted on, to split parts and to far-line
readings.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

MIN_VEHICLES = 10
"""Tracks that must have passed a sensor before its gain is estimated (counted as the chain
detections there: a chain passes a sensor once)."""

MIN_PER_LINE = 3
"""A track's detections on a line for their median to be a reference."""

ITERATIONS = 3
"""Rounds of estimate-and-remove."""


def estimate_gains(features: pd.DataFrame, labels: np.ndarray, n_sensors: int) -> np.ndarray:
    """Log gain of each sensor, estimated from the tracks (see the module docstring).

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections (``sensor``,
        ``line``, ``log_strength``).
    labels : int array (n_detections,)
        Track of each detection (−1 for none), e.g. a first tracking pass's chains.
    n_sensors : int
        Sensors in the layout.

    Returns
    -------
    float array (n_sensors,)
        Each sensor's log gain (dimensionless; the factor is its exponential), the median
        over the estimated sensors removed; 0 for a sensor that fewer than
        :data:`MIN_VEHICLES` tracks passed with :data:`MIN_PER_LINE` detections on its line.
    """
    labels = np.asarray(labels)
    gains = np.zeros(int(n_sensors))
    rows = np.flatnonzero(labels >= 0)
    if rows.size == 0:
        return gains
    sensor = features["sensor"].to_numpy().astype(np.int64)[rows]
    line = features["line"].to_numpy().astype(np.int64)[rows]
    strength = features["log_strength"].to_numpy(dtype=float)[rows]
    # One group per track and line.
    group = labels[rows].astype(np.int64) * (int(line.max()) + 1) + line
    # Dropping a rarely seen sensor's detections may leave a group too small to be a
    # reference: the two conditions are applied until neither removes anything.
    keep = np.isfinite(strength)
    while True:
        ids, counts = np.unique(group[keep], return_counts=True)
        size = np.zeros(group.size, dtype=np.int64)
        size[keep] = counts[np.searchsorted(ids, group[keep])]
        kept = keep & (size >= MIN_PER_LINE)
        kept &= np.bincount(sensor[kept], minlength=gains.size)[sensor] >= MIN_VEHICLES
        if np.array_equal(kept, keep):
            break
        keep = kept
    sensor, strength, group = sensor[keep], strength[keep], group[keep]
    if sensor.size == 0:
        return gains
    for _ in range(ITERATIONS):
        level = strength - gains[sensor]
        reference = pd.Series(level).groupby(group).transform("median").to_numpy()
        median = pd.Series(level - reference).groupby(sensor).median()
        estimated = median.index.to_numpy()
        gains[estimated] += median.to_numpy()
        gains[estimated] -= np.median(gains[estimated])
    return gains


def corrected_features(features: pd.DataFrame, gains: np.ndarray) -> pd.DataFrame:
    """The features with each detection's ``log_strength`` less its sensor's log gain
    (:func:`estimate_gains`), so that strengths compare across sensors."""
    gains = np.asarray(gains, dtype=float)
    sensor = features["sensor"].to_numpy().astype(np.int64)
    return features.assign(log_strength=features["log_strength"].to_numpy() - gains[sensor])
