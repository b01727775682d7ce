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

Offsets that move. NTP resets a sensor's offset at every poll, every 64–1024 s, and an outlier
lasts until the next one: over an hour most sensors have several offsets, and one median over
the whole recording misses an outlier that holds for a minute. With ``memory`` set, a sensor's
offset is also followed in time: the running median of the residuals of the ``memory``
vehicles nearest in time replaces the sensor's overall median where the two differ by more
than :data:`MIN_DRIFT_S` and by more than :data:`DRIFT_SIGNIFICANCE` standard errors of the
running median (from the residuals' running median absolute deviation). A median filter keeps
the steps of an NTP reset sharp. Only vehicles at steady speed measure it
(:data:`DRIFT_SPEED_MPS`): in queues the residuals follow the waits, not the clocks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from flowtrack._arrays import running_median, searchsorted_unordered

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

MEMORY = 21
"""Default vehicles over which a moving offset is followed: at 1,000–2,000 veh/h a sensor's
lanes bring them in under a minute, shorter than the shortest NTP poll (64 s)."""

MIN_DRIFT_S = 0.05
"""Least departure (s) of a sensor's running median from its overall median taken as its
clock having moved: the 50–200 ms outliers, not the 1–20 ms of ordinary NTP offsets nor the
33 ms steps in which residuals come (half the 66 ms sampling period)."""

DRIFT_SPEED_MPS = 15.0
"""Only vehicles at least this fast between their neighbouring detections measure a moving
offset: in queues a vehicle's wait between two sensors makes residuals of seconds, alike for
the vehicles of one queue, which a running median would take for a clock."""

MIN_SPREAD_S = 0.02
"""Floor of a residual's standard deviation, s: the sampling quantisation (66 / √12 ms)
makes the residuals take few values, whose running absolute deviation may be 0."""

DRIFT_SIGNIFICANCE = 4.0
"""Standard errors of the running median a departure must exceed to be taken."""


class _Neighbours(NamedTuple):
    """Where each tracked detection's time is interpolated from (:func:`_neighbours`): what
    the times do not move, so that each iteration of :func:`estimate_offsets` only reads
    them."""

    order: np.ndarray
    """The tracked detections' rows by track, then position."""
    ties: np.ndarray
    """Positions in ``order`` (ascending) of the detections that share a track and a
    position with another: each iteration's times order them."""
    tie_run: np.ndarray
    """Each tie's group: ties of one group share a track and position."""
    at: np.ndarray
    """Positions in ``order`` with a neighbour on each side."""
    before: np.ndarray
    """Position of each ``at``'s neighbour before it."""
    after: np.ndarray
    """Position of each ``at``'s neighbour after it."""
    weight: np.ndarray
    """Interpolation weight of the ``after`` neighbour."""
    span_m: np.ndarray
    """Distance between the two neighbours, m."""


def _neighbours(features: pd.DataFrame, labels: np.ndarray) -> _Neighbours:
    """Each tracked detection's nearest detections before and after it on other sensors in
    the same track. The times only order detections of one track at one position, which
    the cross-sections skip alike: the neighbours' positions do not depend on them."""
    rows = np.flatnonzero(labels >= 0)
    x = features["x_m"].to_numpy()
    rows = rows[np.lexsort((x[rows], labels[rows]))]
    track, x = labels[rows], x[rows]
    n = rows.size
    same = (track[1:] == track[:-1]) & (x[1:] == x[:-1])
    tied = np.r_[same, False] | np.r_[False, same]
    ties = np.flatnonzero(tied)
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
    at, b, a = np.flatnonzero(ok), b[ok], a[ok]
    return _Neighbours(
        order=rows,
        ties=ties,
        tie_run=np.cumsum(~np.r_[False, same])[ties],
        at=at,
        before=b,
        after=a,
        weight=(x[at] - x[b]) / (x[a] - x[b]),
        span_m=x[a] - x[b],
    )


def _residuals(near: _Neighbours, sensor: np.ndarray, t: np.ndarray) -> pd.DataFrame:
    """Each tracked detection's time minus its track's time at its position interpolated
    from its ``near`` neighbours (``residual``, s), and the track's mean speed between those
    two (``speed_mps``)."""
    rows = near.order.copy()
    if near.ties.size:
        tied = rows[near.ties]
        rows[near.ties] = tied[np.lexsort((t[tied], near.tie_run))]
    tt = t[rows]
    tb, ta = tt[near.before], tt[near.after]
    expected = tb + near.weight * (ta - tb)
    return pd.DataFrame(
        {
            "row": rows[near.at],
            "sensor": sensor[rows[near.at]],
            "residual": tt[near.at] - expected,
            "speed_mps": near.span_m / np.maximum(ta - tb, 1e-3),
        }
    )


def estimate_offsets(
    features: pd.DataFrame, labels: np.ndarray, n_sensors: int, memory: int | None = None
) -> np.ndarray:
    """Clock offset of each detection's sensor at the detection's time, seconds (positive: the
    sensor's clock runs ahead).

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
    memory : int, optional
        Vehicles over which a moving offset is followed (see the module docstring); one
        offset per sensor if omitted.

    Returns
    -------
    float array (n_detections,)
        Estimated offsets, s; 0 at sensors that fewer than :data:`MIN_VEHICLES` tracks
        passed and for estimates below :data:`MIN_OFFSET_S`. Without ``memory`` every
        detection of a sensor has the same one (:func:`sensor_offsets` reads it back).

    Notes
    -----
    Medians make the estimate robust to a minority of wrong links in the tracks it is fitted
    on. The interpolation assumes constant speed between the neighbouring detections (one
    sensor spacing, about a second in free flow); in stop-and-go a wait between two sensors
    shows as a residual of either sign, which the median over vehicles averages out but
    which makes the estimates noisier there.
    """
    if memory is not None and int(memory) < 1:
        raise ValueError(f"memory must be a number of vehicles >= 1, got {memory}")
    labels = np.asarray(labels)
    t = features["t_on"].to_numpy(dtype=float)
    sensor = features["sensor"].to_numpy().astype(np.int64)
    offsets = np.zeros(n_sensors)
    drift = np.zeros(t.size)  # each detection's departure from its sensor's offset
    near = _neighbours(features, labels)
    by_sensor = np.lexsort((t, sensor))
    for _ in range(ITERATIONS):
        res = _residuals(near, sensor, t - offsets[sensor] - drift)
        res = res[np.bincount(res["sensor"], minlength=n_sensors)[res["sensor"]] >= MIN_VEHICLES]
        if res.empty:
            break
        median = res.groupby("sensor")["residual"].median()
        seen = median.index.to_numpy()
        # Remove the common part: only offsets relative to the road are identifiable.
        offsets[seen] += median.to_numpy() - np.median(median.to_numpy())
        if memory is not None:
            drift = _drift(res, drift, t, sensor, int(memory), by_sensor)
    offsets = offsets[sensor] + drift
    offsets[np.abs(offsets) < MIN_OFFSET_S] = 0.0
    return offsets


def _drift(
    res: pd.DataFrame,
    drift: np.ndarray,
    t: np.ndarray,
    sensor: np.ndarray,
    memory: int,
    by_sensor: np.ndarray,
):
    """Each detection's departure from its sensor's offset, s, given the residuals ``res``
    on times corrected by both: the running median over the ``memory`` vehicles nearest in
    time of the residuals with only the sensor's offset removed, less their median, at the
    sensor's nearest residual, where it is significant (:data:`MIN_DRIFT_S`,
    :data:`DRIFT_SIGNIFICANCE`), else 0. ``by_sensor`` orders the detections by sensor, then
    ``t``."""
    res = res[res["speed_mps"].to_numpy() >= DRIFT_SPEED_MPS]
    if res.empty:
        return np.zeros(t.size)
    rows = res["row"].to_numpy()
    order = np.lexsort((t[rows], sensor[rows]))
    rows = rows[order]
    residual = res["residual"].to_numpy()[order] + drift[rows]
    by = sensor[rows]
    median = pd.Series(residual).groupby(by).median()
    local = running_median(residual, by, memory)
    spread = np.maximum(1.4826 * running_median(np.abs(residual - local), by, memory), MIN_SPREAD_S)
    # The standard error of a median of m normal values is about 1.25 σ / √m.
    error = 1.25 * spread / np.sqrt(memory)
    departure = local - median.reindex(by).to_numpy()
    significant = (np.abs(departure) > MIN_DRIFT_S) & (
        np.abs(departure) > DRIFT_SIGNIFICANCE * error
    )
    departure = np.where(significant, departure, 0.0)
    # Every detection of a sensor takes the departure at its sensor's residual nearest in time.
    stride = float(t.max() - t.min()) + 1.0
    key = by * stride + (t[rows] - t.min())
    query = sensor * stride + (t - t.min())
    # Searched by sensor, then time, as the keys go: the same answers in any order, faster.
    after = np.clip(searchsorted_unordered(key, query, order=by_sensor), 0, key.size - 1)
    before = np.clip(after - 1, 0, key.size - 1)
    nearest = np.where(np.abs(key[after] - query) < np.abs(key[before] - query), after, before)
    return np.where(by[nearest] == sensor, departure[nearest], 0.0)


def sensor_offsets(features: pd.DataFrame, offsets: np.ndarray, n_sensors: int) -> np.ndarray:
    """Each sensor's median offset over its detections (s; 0 for a sensor without any), from
    the per-detection ``offsets`` of :func:`estimate_offsets`."""
    sensor = features["sensor"].to_numpy().astype(np.int64)
    out = np.zeros(n_sensors)
    if sensor.size:
        median = pd.Series(np.asarray(offsets, dtype=float)).groupby(sensor).median()
        out[median.index.to_numpy()] = median.to_numpy()
    return out


def corrected_features(features: pd.DataFrame, offsets: np.ndarray) -> pd.DataFrame:
    """The features with each detection's ``t_on`` and ``t_off`` moved back by its estimated
    clock offset (s, one per detection, :func:`estimate_offsets`), so that times compare
    across sensors."""
    shift = np.asarray(offsets, dtype=float)
    return features.assign(t_on=features["t_on"] - shift, t_off=features["t_off"] - shift)
