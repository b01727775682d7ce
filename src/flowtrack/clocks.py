"""Per-sensor clock offsets, estimated from tracks and removed from the detection times.

Every sensor stamps its detections with its own NTP-synchronised clock: offsets of a few
milliseconds to tens of milliseconds, and now and then an outlier of 100–200 ms that holds
until the next synchronisation (../shared/docs/sensing.md). An outlier sensor shifts every
vehicle's time at that sensor, so a tracker that trusts the time stamps breaks tracks or
swaps vehicles there, one vehicle after another.

Tracks measure the offsets: at each detection of a track, the residual between its time and
the time the track's other detections say the vehicle passed that position — interpolated
between its nearest detections at the cross-sections before and after — is the
sensor's offset relative to its neighbours. The median over the vehicles a sensor saw
estimates it; removing the estimates and measuring again converges to offsets that are
consistent along the road. Only offsets relative to the road are identifiable: a shift of
every clock by the same amount changes nothing.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

MIN_VEHICLES = 10
"""Tracks that must have passed a sensor before its offset is estimated."""

MIN_OFFSET_S = 0.015
"""Estimates smaller than this (s) are left at 0: below the sampling quantisation they are
noise, not a clock."""

ITERATIONS = 5
"""Rounds of estimate-and-remove."""

SECTION_TOLERANCE_M = 2.0
"""Detections of one track closer than this along the road are one cross-section."""

MAX_SAME_SECTION = 4
"""Detections of one track at one cross-section stepped over (two lines, split parts)."""


def _residuals(features: pd.DataFrame, labels: np.ndarray, t: np.ndarray) -> pd.DataFrame:
    """Each tracked detection's time minus its track's time at its position interpolated
    from the nearest detections before and after it on other sensors."""
    rows = np.flatnonzero(labels >= 0)
    frame = pd.DataFrame(
        {
            "row": rows,
            "track": labels[rows],
            "sensor": features["sensor"].to_numpy()[rows],
            "x": features["x_m"].to_numpy()[rows],
            "t": t[rows],
        }
    ).sort_values(["track", "x", "t"], kind="stable")
    track, sensor = frame["track"].to_numpy(), frame["sensor"].to_numpy()
    x, tt = frame["x"].to_numpy(), frame["t"].to_numpy()
    n = len(frame)
    position = np.arange(n)
    # Nearest neighbour before / after in the same track at another cross-section: the
    # other line's detection at the same position has its own offset, and interpolating
    # through it would split one sensor's offset between the two.
    before = position - 1
    after = position + 1
    for _ in range(MAX_SAME_SECTION):
        b = np.clip(before, 0, n - 1)
        near = (before >= 0) & (track[b] == track) & (np.abs(x[b] - x) < SECTION_TOLERANCE_M)
        before = np.where(near, before - 1, before)
        a = np.clip(after, 0, n - 1)
        near = (after < n) & (track[a] == track) & (np.abs(x[a] - x) < SECTION_TOLERANCE_M)
        after = np.where(near, after + 1, after)
    b, a = np.clip(before, 0, n - 1), np.clip(after, 0, n - 1)
    ok = (
        (before >= 0)
        & (after < n)
        & (track[b] == track)
        & (track[a] == track)
        & (np.abs(x[b] - x) >= SECTION_TOLERANCE_M)
        & (np.abs(x[a] - x) >= SECTION_TOLERANCE_M)
        & (x[a] > x[b])
    )
    w = np.where(ok, (x - x[b]) / np.where(x[a] > x[b], x[a] - x[b], 1.0), 0.0)
    expected = tt[b] + w * (tt[a] - tt[b])
    return pd.DataFrame({"sensor": sensor[ok], "track": track[ok], "residual": (tt - expected)[ok]})


def estimate_offsets(features: pd.DataFrame, labels: np.ndarray, n_sensors: int) -> np.ndarray:
    """Clock offset of every sensor, seconds (positive: its clock runs ahead).

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections (``sensor``,
        ``x_m``, ``t_on``).
    labels : int array
        Track of each detection (−1 for none), e.g. a first tracking pass's chains
        (satellites excluded: a split event's second part is late by construction).
    n_sensors : int
        Sensors in the layout.

    Returns
    -------
    float array (n_sensors,)
        Estimated offsets, s; 0 for sensors that fewer than :data:`MIN_VEHICLES` tracks
        passed and for estimates below :data:`MIN_OFFSET_S`.

    Notes
    -----
    Medians make the estimate robust to a minority of wrong links in the tracks it is fitted
    on. The interpolation assumes constant speed between the neighbouring detections (one
    sensor spacing, about a second in free flow); in stop-and-go a wait between two sensors
    shows as a residual of either sign, which the median over vehicles averages out but
    which makes the estimates noisier there.
    """
    labels = np.asarray(labels)
    offsets = np.zeros(n_sensors)
    t = features["t_on"].to_numpy(dtype=float)
    sensor = features["sensor"].to_numpy()
    for _ in range(ITERATIONS):
        corrected = t - offsets[sensor]
        res = _residuals(features, labels, corrected)
        if res.empty:
            break
        stats = res.groupby("sensor")["residual"].agg(["median", "size"])
        stats = stats[stats["size"] >= MIN_VEHICLES]
        step = np.zeros(n_sensors)
        step[stats.index.to_numpy()] = stats["median"].to_numpy()
        # Remove the common part: only offsets relative to the road are identifiable.
        seen = stats.index.to_numpy()
        if seen.size:
            step[seen] -= np.median(step[seen])
        offsets += step
    offsets[np.abs(offsets) < MIN_OFFSET_S] = 0.0
    return offsets


def corrected_features(features: pd.DataFrame, offsets: np.ndarray) -> pd.DataFrame:
    """The features with each detection's ``t_on`` and ``t_off`` moved by its sensor's
    estimated offset (s), so that times compare across sensors."""
    shift = np.asarray(offsets)[features["sensor"].to_numpy()]
    return features.assign(t_on=features["t_on"] - shift, t_off=features["t_off"] - shift)
