"""From per-detection track labels to the contract's result tables.

Every tracker ends by labelling each detection with a track (or as false); :func:`build_result`
turns those labels into ``assignments``, ``tracks`` and ``trajectories``: it numbers the tracks
in a canonical order, smooths each one with a constant-velocity Kalman filter and RTS smoother
(:mod:`flowtrack.kalman`), and reads each detection's lane from the track's lane-line pattern.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack import kalman
from flowtrack._arrays import names_at
from flowtrack.io import Result

DETECTION_LEAD_M = 0.5
"""A detection starts when the front bumper is about this far (metres) before the sensor
(../shared/docs/sensing.md), so the front bumper is at ``x_sensor − 0.5 m`` at ``t_on``."""

SMOOTHING_Q = 1.0
"""White-acceleration intensity (m²/s³) of the smoothing CV model: a speed variance growth of
1 (m/s)² per second, ordinary traffic accelerations of about 1 m/s²."""

LANE_WINDOW = 5
"""Detections over which a track's lane reading is taken by weighted majority."""


def track_order(features: pd.DataFrame, labels: np.ndarray) -> np.ndarray:
    """Canonical number of each detection's track: tracks sorted by first time then position.

    Returns an int64 array, −1 for detections with a negative label. The numbering depends
    only on the tracks' contents, not on the labels a solver happened to give them.
    """
    labels = np.asarray(labels)
    out = np.full(labels.shape, -1, dtype=np.int64)
    keep = labels >= 0
    if not keep.any():
        return out
    frame = pd.DataFrame(
        {
            "label": labels[keep],
            "t": features["t_on"].to_numpy()[keep],
            "x": features["x_m"].to_numpy()[keep],
        }
    )
    first = frame.groupby("label").agg(t=("t", "min"), x=("x", "min")).sort_values(["t", "x"])
    rank = pd.Series(np.arange(len(first)), index=first.index)
    out[keep] = rank.reindex(frame["label"]).to_numpy()
    return out


def track_states(
    features: pd.DataFrame,
    number: np.ndarray,
    speed_prior_mps: np.ndarray,
    q: float = SMOOTHING_Q,
    smooth: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity state of each detection's track at that detection.

    The front bumper at ``x_sensor − DETECTION_LEAD_M`` is filtered along each track in time
    (:func:`flowtrack.kalman.filter_batch`) from its first detection, whose speed prior
    ``speed_prior_mps`` starts it (variance ``(v/2)² + 1``); ``smooth`` adds the RTS pass.
    ``number`` is the track of each detection (−1: none; those rows get NaN).

    Returns
    -------
    x : (n, 2) array
        Position (m) and speed (m/s).
    P : (n, 2, 2) array
        Their covariance.
    """
    n = len(features)
    x, P = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
    tracked = np.flatnonzero(number >= 0)
    if tracked.size == 0:
        return x, P
    length = np.bincount(number[tracked])
    bucket = _length_buckets(length)[number[tracked]]
    t_all = features["t_on"].to_numpy()
    z_all = features["x_m"].to_numpy() - DETECTION_LEAD_M
    v_all = np.asarray(speed_prior_mps, dtype=float)
    for b in np.unique(bucket):
        rows = tracked[bucket == b]
        padded = kalman.pad_tracks(number[rows], t_all[rows], z_all[rows])
        first = np.zeros(padded.track.size, dtype=np.intp)
        first[padded.row[padded.col == 0]] = np.flatnonzero(padded.col == 0)
        v0 = v_all[rows][first]
        x0, P0 = kalman.initial_state("cv", padded.z[:, 0], v0, 4.0, (0.5 * v0) ** 2 + 1.0)
        r = kalman.measurement_variance(v0)[:, None]
        filtered = kalman.filter_batch(padded.t, padded.z, x0, P0, q, r)
        xs, Ps = filtered.x, filtered.P
        if smooth:
            xs, Ps = kalman.rts_smooth(padded.t, xs, Ps, q)
        x[rows], P[rows] = xs[padded.row, padded.col], Ps[padded.row, padded.col]
    return x, P


FILTER_STEP_COST = 100.0
"""Fixed cost of one filter step over a batch of tracks, in units of one track's share of a
step. ``benchmarks/kalman_throughput.py`` measures the ratio (``step_cost``: 91 µs fixed
against 0.20 µs per track on the 2-core machine, 459, the fixed part loosely); 100 was set
when a track's share of a step cost more. The grouping changes only the speed, never the
states."""


def _length_buckets(length: np.ndarray) -> np.ndarray:
    """Group of each track (by its number of detections ``length``) filtered as one batch.

    A batch costs its longest track's length in steps, each :data:`FILTER_STEP_COST` plus
    one per track: one batch for all tracks would pad every short track to the longest,
    one per track would pay the step overhead once per track. Tracks within 2× in length
    start in one group; going down in length, a group takes in the next one when padding
    it costs less than filtering it on its own.
    """
    octave = np.ceil(np.log2(np.maximum(length, 1))).astype(np.int64)
    present = length > 0
    group = np.zeros(length.size, dtype=np.int64)
    current, longest = None, 0
    for b in np.unique(octave[present])[::-1]:
        members = present & (octave == b)
        n, steps = int(members.sum()), int(length[members].max())
        if current is None or longest * n >= steps * (FILTER_STEP_COST + n):
            current, longest = b, steps
        group[members] = current
    return group


def smooth_tracks(features: pd.DataFrame, number: np.ndarray, q: float = SMOOTHING_Q):
    """RTS-smoothed front-bumper position (m) and speed (m/s) at each detection.

    ``number`` is the track of each detection (−1: none; those rows get NaN). Each track
    starts from its first detection's own occupancy-speed reading (:func:`track_states`).
    """
    x, _ = track_states(features, number, features["occupancy_speed_mps"].to_numpy(), q)
    return x[:, 0], x[:, 1]


def track_lanes(features: pd.DataFrame, number: np.ndarray, n_lanes: int) -> np.ndarray:
    """Lane at each detection of a track: a weighted majority of apparent lanes nearby.

    Over the :data:`LANE_WINDOW` detections of the same track nearest in time, edge-line
    detections (sure of their lane) count three times, inner-line detections once (their
    side reading may be wrong), side-0 readings not at all. −1 for detections in no track.
    """
    n = len(features)
    lane = np.full(n, -1, dtype=np.int32)
    rows = np.flatnonzero(number >= 0)
    if rows.size == 0 or n_lanes < 1:
        return lane
    f = features.iloc[rows]
    line = f["line"].to_numpy()
    weight = np.where((line == 0) | (line == n_lanes), 3.0, 1.0)
    weight[(f["side"].to_numpy() == 0) & (line > 0) & (line < n_lanes)] = 0.0
    order = np.lexsort((f["t_on"].to_numpy(), number[rows]))
    group = number[rows][order]
    apparent = f["lane"].to_numpy()[order]
    # A centred rolling sum within each track, as differences of one running sum.
    pos = np.arange(rows.size)
    first = np.searchsorted(group, group, side="left")
    last = np.searchsorted(group, group, side="right") - 1
    lo = np.maximum(pos - LANE_WINDOW // 2, first)
    hi = np.minimum(pos + LANE_WINDOW // 2, last)
    votes = np.empty((rows.size, n_lanes))
    for k in range(n_lanes):
        running = np.r_[0.0, np.cumsum(np.where(apparent == k, weight[order], 0.0))]
        votes[:, k] = running[hi + 1] - running[lo]
    # Ties (no vote at all) keep the detection's own apparent lane.
    best = np.where(votes.max(axis=1) > 0, votes.argmax(axis=1), apparent)
    lane[rows[order]] = best
    return lane


def _fill_satellites(features, number, satellite, position, speed, lane):
    """Give each satellite the chain's state at its time: position and speed interpolated
    between the chain's detections, the lane of the nearest one."""
    t = features["t_on"].to_numpy()
    chain = (number >= 0) & ~satellite
    frame = pd.DataFrame({"number": number, "t": t, "x": position, "v": speed, "lane": lane})
    ordered = frame[chain].sort_values(["number", "t"])
    sat = np.flatnonzero(satellite & (number >= 0))
    key = ordered["number"].to_numpy() * 1e7 + ordered["t"].to_numpy()
    query = number[sat] * 1e7 + t[sat]
    right = np.clip(np.searchsorted(key, query), 1, max(key.size - 1, 1))
    left = right - 1
    same = ordered["number"].to_numpy()
    ok = (same[np.minimum(left, key.size - 1)] == number[sat]) & (
        same[np.minimum(right, key.size - 1)] == number[sat]
    )
    xs, vs, ls = ordered["x"].to_numpy(), ordered["v"].to_numpy(), ordered["lane"].to_numpy()
    ts = ordered["t"].to_numpy()
    span = np.where(ts[right] > ts[left], ts[right] - ts[left], 1.0)
    w = np.clip((t[sat] - ts[left]) / span, 0.0, 1.0)
    # Before its chain's first detection or after its last, a satellite's neighbour on the
    # other side belongs to another track: take the own one.
    own_left = same[left] == number[sat]
    nearest = np.where(own_left & ((w < 0.5) | (same[right] != number[sat])), left, right)
    position, speed, lane = position.copy(), speed.copy(), lane.copy()
    position[sat] = np.where(ok, xs[left] + w * (xs[right] - xs[left]), xs[nearest])
    speed[sat] = np.where(ok, vs[left] + w * (vs[right] - vs[left]), vs[nearest])
    lane[sat] = ls[nearest]
    return position, speed, lane


def build_result(
    detections: pd.DataFrame,
    features: pd.DataFrame,
    labels: np.ndarray,
    n_lanes: int,
    q: float = SMOOTHING_Q,
    satellite: np.ndarray | None = None,
) -> Result:
    """The contract's result tables from a label per detection.

    Parameters
    ----------
    detections : DataFrame
        The input detections (``det_id`` is used), in the same row order as ``features``.
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    labels : array of int
        Track label of each detection, any non-negative integers; negative = judged false.
    n_lanes : int
        Number of lanes of the layout.
    q : float
        Smoothing process noise, m²/s³.
    satellite : bool array, optional
        Detections attached to their track beside its chain (a split event's second part, a
        far-line reading, a merged report whose stronger member the track is;
        :mod:`flowtrack.satellites`): assigned to the track but left out
        of its smoothing and lane reading, and given the state of the chain at their time.

    Returns
    -------
    Result
        ``assignments`` (``det_id, track_id``; one row per detection, empty track id for a
        false detection), ``tracks`` (``track_id, t_start, t_end`` s, ``x_start_m, x_end_m``,
        ``n_detections, mean_speed_mps, lane_changes``) and ``trajectories`` (``track_id, t``
        s, ``x_m`` front bumper, ``lane, speed_mps``: the smoothed state at each detection).
        Track ids are ``T000001``, ... in order of first detection time.
    """
    number = track_order(features, labels)
    chain = number if satellite is None else np.where(satellite, -1, number)
    position, speed = smooth_tracks(features, chain, q)
    lane = track_lanes(features, chain, n_lanes)
    if satellite is not None and satellite.any():
        position, speed, lane = _fill_satellites(features, number, satellite, position, speed, lane)
    names = np.array(
        [f"T{i + 1:06d}" for i in range(int(number.max()) + 1 if number.size else 0)], dtype=object
    )
    track_id = names_at(names, number)
    assignments = pd.DataFrame({"det_id": detections["det_id"].to_numpy(), "track_id": track_id})

    rows = np.flatnonzero(number >= 0)
    traj = pd.DataFrame(
        {
            "track_id": track_id[rows],
            "number": number[rows],
            "t": features["t_on"].to_numpy()[rows],
            "x_m": position[rows],
            "lane": lane[rows],
            "speed_mps": speed[rows],
        }
    ).sort_values(["number", "t", "x_m"], kind="stable")
    grouped = traj.groupby("number", sort=True)
    tracks = grouped.agg(
        track_id=("track_id", "first"),
        t_start=("t", "first"),
        t_end=("t", "last"),
        x_start_m=("x_m", "first"),
        x_end_m=("x_m", "last"),
        n_detections=("t", "size"),
        speed=("speed_mps", "mean"),
    )
    same_track = traj["number"].to_numpy()[1:] == traj["number"].to_numpy()[:-1]
    changed = same_track & (traj["lane"].to_numpy()[1:] != traj["lane"].to_numpy()[:-1])
    tracks["lane_changes"] = np.bincount(
        traj["number"].to_numpy()[1:][changed], minlength=len(tracks)
    ).astype(np.int32)
    duration = tracks["t_end"] - tracks["t_start"]
    travelled = tracks["x_end_m"] - tracks["x_start_m"]
    tracks["mean_speed_mps"] = np.where(
        duration > 0.5, travelled / duration.clip(lower=0.5), tracks["speed"]
    )
    tracks = tracks.drop(columns="speed").reset_index(drop=True)
    tracks = tracks[
        [
            "track_id",
            "t_start",
            "t_end",
            "x_start_m",
            "x_end_m",
            "n_detections",
            "mean_speed_mps",
            "lane_changes",
        ]
    ]
    trajectories = traj.drop(columns="number").reset_index(drop=True)
    return Result(assignments=assignments, tracks=tracks, trajectories=trajectories)


def summarise(result: Result) -> dict:
    """Headline figures of a result: vehicles (tracks with ≥ 3 detections), tracks, false
    detections, mean speed (m/s, over those vehicles) and vehicles per lane (their most
    frequent lane)."""
    tracks = result.tracks
    vehicles = tracks[tracks["n_detections"] >= 3]
    traj = result.trajectories
    main_lane = (
        traj[traj["track_id"].isin(vehicles["track_id"])]
        .groupby("track_id")["lane"]
        .agg(lambda s: int(s.mode().iloc[0]))
    )
    return {
        "vehicles": len(vehicles),
        "tracks": len(tracks),
        "false_detections": int((result.assignments["track_id"] == "").sum()),
        "mean_speed_mps": float(vehicles["mean_speed_mps"].mean()) if len(vehicles) else None,
        "vehicles_per_lane": {
            int(k): int(v) for k, v in main_lane.value_counts().sort_index().items()
        },
    }
