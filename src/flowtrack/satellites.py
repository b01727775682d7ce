"""Satellite detections: the extra events a vehicle leaves beside its chain of detections.

A vehicle's track is a chain along its lane's sensors. Two kinds of real detections do not
fit in that chain: the second part of a *split* event (a long vehicle whose field dips between
axles fires the same sensor twice) and a *far-line* detection (a heavy vehicle seen by the
outer line of the next lane, on the side facing it). Left to the chain, they are called
false, or worse, the far-line ones form a "ghost" track in the next lane.

A single-commodity flow cannot hang a satellite on a chain: flow that enters a node may leave
by any of its edges, so a satellite detour would be a back door between chains. Satellites
are therefore attached after the flow is solved, by :func:`absorb`, which compares
likelihoods: each candidate satellite's score against the best host detection of another
track (:func:`flowtrack.costs.split_loglik`, :func:`flowtrack.costs.far_loglik`), and each
track made only of candidate satellites against its own score in the solution. A track is
dissolved into satellites when they explain its detections better than it does.

A far-line reading may also hold another vehicle's own reading: when the heavy vehicle's far
event and a vehicle of the line's own lane overlap at the sensor, it reports one event, with
the stronger field's strength and side. :func:`swallowed` gives such a report to the own-lane
vehicle where its field is the likelier stronger one (``bench_errors.py`` had found these
reports the largest class of lost detections on ``free``: 0.31 of them, at c09b5c6).

A split event's first part is no satellite but its occupancy is only part of the vehicle's:
:func:`split_occupancy` gives the links into it (:func:`flowtrack.costs.link_loglik`) the
whole event's occupancy as a second reading.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack import costs
from flowtrack._arrays import ragged_arange, searchsorted_many
from flowtrack.costs import LinkModel
from flowtrack.layout import Layout, line_bounds_lane

MAX_SPLIT_GAP_S = 5.0
"""Longest gap between the two parts of a split event considered, s."""


def split_candidates(model: LinkModel, features: pd.DataFrame) -> pd.DataFrame:
    """Each detection and the next one at its sensor, and the next one there on its side,
    where that can be a split's second part (on an inner line the other lane's vehicle may
    pass between the two parts, on the other side).

    Returns ``host``, ``satellite`` (detection rows) and ``score`` (nats, positive ones
    only).
    """
    sensor = features["sensor"].to_numpy()
    t_on = features["t_on"].to_numpy(dtype=float)
    side = features["side"].to_numpy()
    # One group per sensor and side reading (−1, 0, +1).
    by_side = sensor.astype(np.int64) * 3 + side + 1
    after = np.stack([_next_in_group(sensor, t_on), _next_in_group(by_side, t_on)], axis=1)
    # Each detection's two candidates once, the lower first (−1: none): read row by row,
    # the pairs come by host, then satellite, without a sort.
    after.sort(axis=1)
    after[after[:, 0] == after[:, 1], 0] = -1
    some = after.ravel() >= 0
    a, b = np.repeat(np.arange(len(features)), 2)[some], after.ravel()[some]
    gap = t_on[b] - features["t_off"].to_numpy(dtype=float)[a]
    slack = _slack_s(model)
    ok = (gap >= -slack) & (gap <= MAX_SPLIT_GAP_S)
    a, b, gap = a[ok], b[ok], gap[ok]
    strength = features["log_strength"].to_numpy()
    score = costs.split_loglik(model, gap, strength[b] - strength[a], side[a] == side[b])
    return _positive(a, b, score)


def _spacing_m(layout: Layout) -> float:
    """The median sensor spacing along line 0, m."""
    return float(np.median(np.diff(np.sort(layout.x_m[layout.line == 0]))))


def _slack_s(model: LinkModel) -> float:
    """Four timing sigmas of a difference of two detections' times, s."""
    return 4.0 * np.sqrt(2.0) * model.sigma_time_s


def _next_in_group(group: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Each row's next row after it in time in its ``group`` (−1: none)."""
    order = np.lexsort((np.arange(t.size), t, group))
    a, b = order[:-1], order[1:]
    same = group[a] == group[b]
    out = np.full(t.size, -1, dtype=np.int64)
    out[a[same]] = b[same]
    return out


def split_occupancy(model: LinkModel, features: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Each detection's occupancy (s) read as the first part of a split event, with the log
    probability of that reading: from its ``t_on`` to the ``t_off`` of its best
    :func:`split_candidates` second part on the same side, at half of ``σ(score)`` (the
    part's split score against false as odds): the part may as well be the next vehicle's
    own event, which no score here can tell, so the detection's own reading keeps at least
    half. NaN and −inf where it has none. Parts on opposite sides are left out: they are as
    often two vehicles passing an inner line one after the other in the two lanes."""
    joined = np.full(len(features), np.nan)
    log_weight = np.full(len(features), -np.inf)
    c = split_candidates(model, features)
    side = features["side"].to_numpy()
    c = c[side[c["host"].to_numpy()] == side[c["satellite"].to_numpy()]]
    if c.empty:
        return joined, log_weight
    best = c.sort_values(["host", "score"], ascending=[True, False]).drop_duplicates("host")
    host, sat = best["host"].to_numpy(), best["satellite"].to_numpy()
    joined[host] = (
        features["t_off"].to_numpy(dtype=float)[sat] - features["t_on"].to_numpy(dtype=float)[host]
    )
    log_weight[host] = np.log(0.5) - np.logaddexp(0.0, -best["score"].to_numpy())
    return joined, log_weight


def far_candidates(
    model: LinkModel,
    features: pd.DataFrame,
    layout: Layout,
    speed_mps: np.ndarray,
    lane: np.ndarray,
) -> pd.DataFrame:
    """Detections on a line that does not bound a passing vehicle's lane, co-timed with it.

    For each host detection on a line bounding its vehicle's ``lane``, the detections at the
    sensors of the outer lines of the neighbouring lanes within one and a half sensor
    spacings, near the time the vehicle passes them at ``speed_mps``.

    Returns ``host``, ``satellite`` and ``score`` (nats, positive ones only).
    """
    sensor = features["sensor"].to_numpy().astype(np.int64)
    t_on = features["t_on"].to_numpy(dtype=float)
    x = features["x_m"].to_numpy(dtype=float)
    empty = _positive(*(np.zeros(0, dtype=np.int64),) * 2, np.zeros(0))
    if t_on.size == 0 or layout.n_lanes < 2:
        return empty
    reach = 1.5 * _spacing_m(layout)
    order = np.lexsort((np.arange(t_on.size), t_on, sensor))
    t0 = float(t_on.min())
    stride = float(t_on.max() - t0) + reach / model.v_min_mps + 10.0
    key = sensor[order] * stride + (t_on[order] - t0)
    parts = []
    for k in range(layout.n_lanes):
        hosts = np.flatnonzero(
            (lane == k)
            & ((features["line"].to_numpy() == k) | (features["line"].to_numpy() == k + 1))
        )
        far = np.flatnonzero((layout.line == k - 1) | (layout.line == k + 2))
        if hosts.size == 0 or far.size == 0:
            continue
        far_x = layout.x_m[far]
        by_x = np.argsort(far_x)
        lo = np.searchsorted(far_x[by_x], x[hosts] - reach, side="left")
        hi = np.searchsorted(far_x[by_x], x[hosts] + reach, side="right")
        q_host = np.repeat(hosts, hi - lo)
        q_sensor = far[by_x][ragged_arange(lo, hi - lo)]
        dx = layout.x_m[q_sensor] - x[q_host]
        mean, var = costs.travel_prediction(model, dx, speed_mps[q_host])
        var = (
            var + 2.0 * model.sigma_time_s**2 + model.p_time_outlier * model.sigma_time_outlier_s**2
        )
        half = 4.0 * np.sqrt(var)
        base = q_sensor * stride + (t_on[q_host] - t0 + mean)
        first, last = searchsorted_many(key, base - half, base + half)
        count = last - first
        a = np.repeat(q_host, count)
        b = order[ragged_arange(first, count)]
        j = np.repeat(np.arange(q_host.size), count)
        strength = features["log_strength"].to_numpy()
        time = costs.time_loglik(
            model, t_on[b] - t_on[a], mean[j], var[j] - 2 * model.sigma_time_s**2
        )
        score = costs.far_loglik(
            model,
            time,
            np.full(a.size, k),
            features["line"].to_numpy()[b],
            features["side"].to_numpy()[b],
            strength[b] - strength[a],
            strength[a],
        )
        parts.append(_positive(a, b, score))
    return pd.concat([empty, *parts], ignore_index=True) if parts else empty


def candidates(model: LinkModel, features: pd.DataFrame, layout: Layout, predictor) -> pd.DataFrame:
    """Every satellite candidate: :func:`split_candidates` and :func:`far_candidates`, with
    each host's lane the most probable one of ``predictor`` (a
    :class:`flowtrack.graph.LinkPredictor` over ``features``' rows).

    Returns ``host``, ``satellite`` and ``score`` (nats, positive ones only).
    """
    lane = _likeliest_lanes(predictor, len(features))
    return pd.concat(
        [
            split_candidates(model, features),
            far_candidates(model, features, layout, predictor.speed_mps, lane),
        ],
        ignore_index=True,
    )


def reach_s(
    model: LinkModel, features: pd.DataFrame, layout: Layout, speed_mps: np.ndarray
) -> np.ndarray:
    """How far in time (s, either way) a detection's satellites can be from it as a host:
    the longest of :func:`split_candidates`' gap after its end and :func:`far_candidates`'
    time window at its speed. A caller that scores only some detections (a window) needs
    the hosts this close to them."""
    occupancy = features["t_off"].to_numpy(dtype=float) - features["t_on"].to_numpy(dtype=float)
    split = occupancy + MAX_SPLIT_GAP_S + _slack_s(model)
    if layout.n_lanes < 2 or not len(features):
        return split
    reach = np.full(len(features), 1.5 * _spacing_m(layout))
    mean, var = costs.travel_prediction(model, reach, speed_mps)
    var = var + 2.0 * model.sigma_time_s**2 + model.p_time_outlier * model.sigma_time_outlier_s**2
    return np.maximum(split, mean + 4.0 * np.sqrt(var))


def _likeliest_lanes(predictor, n: int) -> np.ndarray:
    """The most probable lane of each of ``predictor``'s ``n`` rows."""
    return np.argmax(predictor.lane_prob(np.arange(n)), axis=1)


def _positive(host, satellite, score) -> pd.DataFrame:
    keep = np.isfinite(score) & (score > 0)
    return pd.DataFrame(
        {
            "host": np.asarray(host)[keep].astype(np.int64),
            "satellite": np.asarray(satellite)[keep].astype(np.int64),
            "score": np.asarray(score, dtype=float)[keep],
        }
    )


def absorb(
    labels: np.ndarray,
    candidates: pd.DataFrame,
    track_score: pd.Series,
) -> tuple[np.ndarray, np.ndarray]:
    """Attach satellites to their hosts' tracks where that explains the data better.

    Parameters
    ----------
    labels : int array (n_detections,)
        Track of each detection, −1 false.
    candidates : DataFrame
        ``host``, ``satellite``, ``score`` (nats) from :func:`split_candidates` and
        :func:`far_candidates`.
    track_score : Series
        Log-likelihood ratio of each track in the solution (nats), indexed by label.

    Returns
    -------
    labels : int array
        New labels: a false detection with a positive satellite score joins its best host's
        track; a track whose detections' satellite scores (as satellites of other tracks)
        sum to more than its own score is dissolved: those detections join their hosts'
        tracks, the others are left false.
    satellite : bool array
        Detections now attached as satellites.

    Notes
    -----
    Greedy and local: a satellite takes its single best host, and hosts inside a dissolved
    track are not used (decided in one round). It never breaks or merges chains.
    """
    labels = np.asarray(labels).copy()
    is_sat = np.zeros(labels.size, dtype=bool)
    if candidates.empty:
        return labels, is_sat
    c = candidates.assign(
        host_track=labels[candidates["host"]], sat_track=labels[candidates["satellite"]]
    )
    c = c[(c["host_track"] >= 0) & (c["host_track"] != c["sat_track"])]
    best = c.sort_values(["satellite", "score", "host"], ascending=[True, False, True])
    best = best.drop_duplicates("satellite")
    # What dissolving a track yields: its members' satellite scores (the others become false).
    gain = best[best["sat_track"] >= 0].groupby("sat_track")["score"].sum()
    dissolve = gain.index[gain.to_numpy() > track_score.reindex(gain.index).to_numpy()]
    best = best[~best["host_track"].isin(dissolve)]
    take = (best["sat_track"] < 0) | best["sat_track"].isin(dissolve)
    best = best[take]
    labels[best["satellite"].to_numpy()] = best["host_track"].to_numpy()
    is_sat[best["satellite"].to_numpy()] = True
    return labels, is_sat


def swallowed(
    model: LinkModel,
    features: pd.DataFrame,
    layout: Layout,
    predictor,
    labels: np.ndarray,
    satellite: np.ndarray,
    attachable: np.ndarray,
) -> np.ndarray:
    """Give a far-line satellite to the vehicle whose own reading it swallowed.

    When a heavy vehicle B of the next lane is seen by a line ``L`` just as a vehicle A of
    a lane that ``L`` bounds passes it, the two events overlap and the sensor reports one:
    it starts at the earlier entry (often B's, which is why :func:`absorb` hangs it on B as
    a far-line reading) and carries the stronger member's strength and side. A's chain then
    has no reading at that sensor. The report is A's if A's field was the stronger.

    For each attachable satellite ``R`` of a track B, on a line not bounding B's lane, and
    each other track A whose lane ``L`` bounds, that has no chain detection at ``R``'s
    sensor and whose nearest chain detection within half a sensor spacing puts its passage
    (at its speed) inside ``R``'s interval, ``4√2 σ_t`` wider at either end (the search
    looks as far in time as a vehicle at half the local speed needs for that distance, so
    a far slower track is not found): with A's reading merged (probability
    ``1 − p_miss``) the report's log strength ``s`` is the larger of A's own, predicted by
    A's track on ``L`` (:meth:`flowtrack.graph.LinkPredictor.signature`), and B's far one
    (B's chain reading nearest ``R`` plus ``far_strength_log_ratio``, spread
    ``sigma_far_strength``); with A missed (``p_miss``) it is B's far reading alone. ``R``
    goes to the A for which A's being the stronger is the likelier explanation, the side
    reading weighed by :func:`flowtrack.costs.side_probability` for the dominant vehicle.

    Returns
    -------
    labels : int array
        ``labels`` with those satellites moved; ``satellite`` is unchanged (they stay
        satellites, of their new track).
    """
    labels = np.asarray(labels).copy()
    sat = np.flatnonzero(np.asarray(satellite) & np.asarray(attachable) & (labels >= 0))
    chain = np.flatnonzero((labels >= 0) & ~np.asarray(satellite))
    if sat.size == 0 or chain.size == 0 or layout.n_lanes < 2:
        return labels
    sensor = features["sensor"].to_numpy().astype(np.int64)
    line = features["line"].to_numpy().astype(np.int64)
    x = features["x_m"].to_numpy(dtype=float)
    t_on = features["t_on"].to_numpy(dtype=float)
    t_off = features["t_off"].to_numpy(dtype=float)
    strength = features["log_strength"].to_numpy(dtype=float)
    side = features["side"].to_numpy()
    lane = _likeliest_lanes(predictor, len(features))
    speed = np.maximum(predictor.speed_mps, model.v_min_mps)
    reach = 0.5 * _spacing_m(layout)
    slack = _slack_s(model)
    # How long a vehicle at half the local speed takes over ``reach``.
    lag = reach / np.maximum(0.5 * speed[sat], model.v_min_mps)

    # Chain detections near each satellite in time, then in space.
    order = chain[np.argsort(t_on[chain], kind="stable")]
    lo = np.searchsorted(t_on[order], t_on[sat] - slack - lag, "left")
    hi = np.searchsorted(t_on[order], t_off[sat] + slack + lag, "right")
    r = np.repeat(sat, hi - lo)
    h = order[ragged_arange(lo, hi - lo)]
    dx = x[r] - x[h]
    near = np.abs(dx) <= reach
    r, h, dx = r[near], h[near], dx[near]
    if r.size == 0:
        return labels
    # The nearest chain detection of each track to each satellite, in space.
    first = np.lexsort((np.abs(dx), labels[h], r))
    r, h, dx = r[first], h[first], dx[first]
    keep = np.r_[True, (r[1:] != r[:-1]) | (labels[h][1:] != labels[h][:-1])]
    r, h, dx = r[keep], h[keep], dx[keep]
    own = labels[h] == labels[r]
    if not own.any():
        return labels
    # B: the satellite's own track, nearest chain reading; R must be far for B's lane.
    host = np.full(len(features), -1, dtype=np.int64)
    host[r[own]] = h[own]
    cand = ~own & (host[r] >= 0)
    r, h, dx = r[cand], h[cand], dx[cand]
    b = host[r]
    far_for_b = ~line_bounds_lane(line[r], lane[b])
    bounds_a = line_bounds_lane(line[r], lane[h])
    t_a = t_on[h] + dx / speed[h]
    inside = (t_a >= t_on[r] - slack) & (t_a <= t_off[r] + slack)
    # A's chain has its own reading at the satellite's sensor: the report is not A's.
    key = labels[chain] * np.int64(layout.n_sensors) + sensor[chain]
    seen = np.isin(labels[h] * np.int64(layout.n_sensors) + sensor[r], key)
    ok = far_for_b & bounds_a & inside & ~seen
    r, h, b = r[ok], h[ok], b[ok]
    if r.size == 0:
        return labels

    _, _, mu_a, var_a, same = predictor.signature(h, r, line[h] == line[r])
    sd_a = np.sqrt(
        var_a + np.where(same, model.sigma_log_strength_same, model.sigma_log_strength_other) ** 2
    )
    gain = costs.stronger_member_log_odds(
        model,
        strength[r],
        mu_a,
        sd_a,
        strength[b] + model.far_strength_log_ratio,
        np.log(costs.side_probability(model, lane[h], line[r], side[r])),
        np.log(costs.side_probability(model, lane[b], line[r], side[r], 1.0)),
    )
    best = np.lexsort((-gain, r))
    best = best[np.r_[True, r[best][1:] != r[best][:-1]]]
    best = best[gain[best] > 0]
    labels[r[best]] = labels[h[best]]
    return labels
