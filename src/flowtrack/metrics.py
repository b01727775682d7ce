"""Scoring a result against ground truth.

:func:`evaluate` compares a :class:`flowtrack.io.Result` with a :class:`flowtrack.io.Truth`
and returns :class:`Scores`. The definitions below are the project's; every later feature
and every published figure is measured with them.

Detection-level identity (Ristani et al., ECCV 2016 workshops, computed over detections)
    The truth detections are the ``truth_detections`` rows with a ``vehicle_id`` (kinds
    ``vehicle``, ``split``, ``merged`` — credited to the dominating vehicle — and
    ``far_lane``); ``false`` rows belong to no vehicle. The vehicle × track contingency
    counts the detections each pair shares. Vehicles and tracks are matched one-to-one so
    that the matched pairs share as many detections as possible (an optimal, not a greedy,
    matching). ``idtp`` is the number of detections shared by matched pairs, ``idfp`` the
    number of detections inside tracks minus ``idtp`` (false detections inside a track count
    here), ``idfn`` the number of truth detections minus ``idtp`` (detections left out or in
    an unmatched track). ``idp = idtp / (idtp + idfp)``, ``idr = idtp / (idtp + idfn)``,
    ``idf1 = 2 idtp / (2 idtp + idfp + idfn)``.
``track_accuracy``
    The share of truth vehicles with at least 3 detections whose matched track holds at
    least 95 % of the vehicle's detections and at least 95 % of whose detections belong to
    that vehicle.
``id_switches``
    Over each vehicle's detections in time order that are in some track, the number of
    times the track id changes (summed over vehicles).
``fragmentations``
    Over vehicles, the number of distinct tracks holding the vehicle's detections minus one
    (vehicles in no track count zero).
``false_tracks``
    Tracks more than half of whose detections are false (belong to no vehicle).
``count_error``
    (tracks with ≥ 3 detections) − (vehicles with ≥ 3 detections); ``count_error_rel``
    divides it by the second number.
``speed_mae_mps``
    Mean absolute difference (m/s) between ``speed_mps`` at each trajectory row of a matched
    track and its matched vehicle's truth speed, linearly interpolated in time; rows outside
    the vehicle's truth time span are left out. Needs truth trajectories.
Position-level MOT metrics (TrackEval 1.3.0: CLEAR MOT, Identity, HOTA)
    Truth front-bumper positions and track positions are linearly interpolated onto the
    integer seconds of a common clock (1 Hz) within each one's time span, keeping the
    samples inside the sensor-covered stretch ``[min x_m, max x_m]`` of the layout when one
    is given. A truth sample and a track sample at the same second have similarity
    ``max(0, 1 − d / (2 gate_m))`` when in the same lane (``d`` the distance along the road,
    metres), else 0, so TrackEval's 0.5 threshold of CLEAR and Identity is exactly
    ``d ≤ gate_m``. Reported: ``mota``, ``motp_m`` (mean distance of matched samples,
    metres), ``mot_id_switches``, ``pos_idf1`` and ``hota`` (mean over TrackEval's α grid),
    with ``deta`` and ``assa``.

Ratios whose denominator is zero are undefined: NaN in :class:`Scores`, ``null`` in JSON.

Notes
-----
The matching is a sparse maximum-weight bipartite matching
(:func:`scipy.sparse.csgraph.min_weight_full_bipartite_matching`) on the vehicle × track
contingency. One dummy column per vehicle makes a full matching always exist; real edges
weigh ``shared · (n_vehicles + 1)`` and dummies 1, so the dummies (at most ``n_vehicles`` of
them) can never outweigh one shared detection and the optimum maximises the shared count.
Ties between optima are broken by the solver; the counts do not depend on the choice, but
``track_accuracy`` and ``speed_mae_mps`` can in rare tied cases.

TrackEval's metrics build dense id × id matrices per sequence, which an hour of a road
(thousands of ids) would make gigabytes. The samples are therefore split into connected
components of the graph linking every truth and track id that ever have a positive
similarity (for CLEAR and Identity: similarity ≥ 0.5). No pair across components can be
matched, so scoring components as separate sequences and combining them with TrackEval's
own ``combine_sequences`` gives the same counts, up to TrackEval's tie-breaking and its
habit of keeping CLEAR's previous-frame memory across frames where a sequence has no truth
or no track. A component with more than ``MAX_SEQUENCE_IDS`` ids (dense congestion ties a
whole queue together under a 10 m HOTA reach) is cut into time windows; an id crossing a
cut is scored as two, which makes the figures approximate and slightly optimistic (the
position IDF1 can only rise: the halves of a cut id may match different partners).
``mot_split_ids`` reports how many ids were cut (0 means the figures are exact). On ten
minutes of the benchmark's dense synthetic traffic (1,333 vehicles, 1,677 tracks, one
component), cutting 305 ids changed no figure in the fifth decimal; cutting 580 raised
``pos_idf1`` and ``hota`` by 0.002, cutting 1,460 by 0.006. The benchmark's hour
(``benchmarks/bench_metrics.py``: 8,000 vehicles, 10,070 tracks) cuts 2,289 of 18,070 ids.

Time order of detections (for ``id_switches``) comes from ``t_on`` when ``detections`` are
passed, otherwise from the row order of ``truth_detections``, which the contract's writers
keep in time order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.sparse.csgraph import connected_components, min_weight_full_bipartite_matching

from flowtrack._arrays import names_at
from flowtrack.io import Result, Truth

MIN_DETECTIONS = 3
"""Vehicles and tracks with fewer detections are left out of track accuracy and the count."""

ACCURATE_SHARE = 0.95
"""Both shares a vehicle's matched track must reach for the vehicle to count as accurate."""

MAX_SEQUENCE_IDS = 2000
"""Truth plus track ids per TrackEval sequence (bounds its dense matrices)."""


@dataclass(frozen=True)
class Scores:
    """Scores of one result against its ground truth (definitions in :mod:`flowtrack.metrics`).

    Counts are detections unless named otherwise (``*_samples`` are 1 Hz position samples,
    ``mot_id_switches`` and ``mot_split_ids`` count ids). Units: ``speed_mae_mps`` m/s,
    ``motp_m`` and ``gate_m`` metres; the rest are shares in [0, 1] (``mota`` can be
    negative) or counts. NaN marks an undefined ratio or a metric that needs data the case
    lacks. ``per_vehicle`` has one row per truth vehicle:
    ``vehicle_id, n_det, track_id`` (matched track, ``""`` if none), ``shared`` (detections in
    common with it), ``n_tracks`` (distinct tracks holding its detections), ``id_switches``,
    ``accurate`` (bool) and ``speed_mae_mps`` (m/s, NaN without truth trajectories).
    """

    idf1: float
    idp: float
    idr: float
    idtp: int
    idfp: int
    idfn: int
    track_accuracy: float
    id_switches: int
    fragmentations: int
    false_tracks: int
    count_error: int
    count_error_rel: float
    speed_mae_mps: float
    mota: float
    motp_m: float
    mot_id_switches: float
    pos_idf1: float
    hota: float
    deta: float
    assa: float
    n_truth_detections: int
    n_track_detections: int
    n_false_detections: int
    n_vehicles: int
    n_tracks: int
    n_vehicles_min3: int
    n_tracks_min3: int
    n_truth_samples: int
    n_track_samples: int
    mot_split_ids: int
    gate_m: float
    per_vehicle: pd.DataFrame = field(repr=False, compare=False)

    def to_series(self) -> pd.Series:
        """All scalar scores as a float/int Series indexed by name (NaN where undefined)."""
        return pd.Series(self._scalars(), dtype=object).infer_objects()

    def to_dict(self) -> dict:
        """All scalar scores as a JSON-safe dict: Python numbers, ``None`` where undefined."""
        out = {}
        for name, value in self._scalars().items():
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            out[name] = value
        return out

    def to_text(self) -> str:
        """A readable table of the scores, grouped as in the module documentation."""
        d = self.to_dict()
        groups = [
            (
                "Detection-level identity (over detections)",
                ["idf1", "idp", "idr", "idtp", "idfp", "idfn"],
            ),
            (
                "Tracks",
                [
                    "track_accuracy",
                    "id_switches",
                    "fragmentations",
                    "false_tracks",
                    "count_error",
                    "count_error_rel",
                    "speed_mae_mps",
                ],
            ),
            (
                f"Position-level MOT at 1 Hz (TrackEval, gate {self.gate_m:g} m, same lane)",
                ["mota", "motp_m", "mot_id_switches", "pos_idf1", "hota", "deta", "assa"],
            ),
            (
                "Counts",
                [
                    "n_truth_detections",
                    "n_track_detections",
                    "n_false_detections",
                    "n_vehicles",
                    "n_tracks",
                    "n_vehicles_min3",
                    "n_tracks_min3",
                    "n_truth_samples",
                    "n_track_samples",
                    "mot_split_ids",
                ],
            ),
        ]
        width = max(len(name) for _, names in groups for name in names) + 2
        lines = []
        for title, names in groups:
            lines.append(title)
            for name in names:
                lines.append(f"  {name:<{width}}{_format(d[name])}")
        return "\n".join(lines)

    def _scalars(self) -> dict:
        return {
            f.name: _plain(getattr(self, f.name)) for f in fields(self) if f.name != "per_vehicle"
        }


def _plain(value):
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    return float(value)


def _format(value) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return str(value)
    return f"{value:.4f}"


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den else math.nan


# --------------------------------------------------------------------------- evaluation


def evaluate(
    result: Result,
    truth: Truth,
    gate_m: float = 5.0,
    *,
    sensors: pd.DataFrame | None = None,
    detections: pd.DataFrame | None = None,
) -> Scores:
    """Score ``result`` against ``truth``.

    Parameters
    ----------
    result : flowtrack.io.Result
        Assignments (one row per detection, ``track_id`` empty for judged false), tracks and
        trajectories (``t`` s, ``x_m`` m, ``lane``, ``speed_mps`` m/s).
    truth : flowtrack.io.Truth
        Truth detections, vehicles and, optionally, trajectories.
    gate_m : float
        Distance gate of the position-level metrics, metres (same lane, ``d ≤ gate_m``).
    sensors : DataFrame, optional
        The layout (``x_m`` in metres); position samples outside ``[min x_m, max x_m]`` are
        left out. Without it every sample counts.
    detections : DataFrame, optional
        The detections (``det_id``, ``t_on`` in seconds), for the time order of each
        vehicle's detections; without it the row order of ``truth.detections`` is used.

    Returns
    -------
    Scores

    Raises
    ------
    ValueError
        When the assignments name a detection that is not in the truth, a truth detection
        is missing from ``detections``, or ``gate_m`` is not positive.
    """
    if not gate_m > 0:
        raise ValueError(f"gate_m must be positive metres, got {gate_m}")
    det = _DetectionFrame.build(result, truth, detections)
    ident = _identity(det)
    events = _track_events(det, ident)
    speed = _speed_errors(det, ident, result.trajectories, truth.trajectories)
    mot = _position_metrics(result.trajectories, truth.trajectories, gate_m, sensors)

    v3 = det.n_vehicle_det >= MIN_DETECTIONS
    n_vehicles_min3 = int(v3.sum())
    n_tracks_min3 = int((det.n_track_det >= MIN_DETECTIONS).sum())
    matched = ident.match >= 0
    track_of_vehicle = np.full(det.vehicle_ids.size, "", dtype=object)
    track_of_vehicle[matched] = det.track_ids[ident.match[matched]]
    per_vehicle = pd.DataFrame(
        {
            "vehicle_id": det.vehicle_ids,
            "n_det": det.n_vehicle_det,
            "track_id": track_of_vehicle,
            "shared": ident.shared,
            "n_tracks": events.n_tracks,
            "id_switches": events.switches,
            "accurate": events.accurate,
            "speed_mae_mps": speed.per_vehicle,
        }
    )
    return Scores(
        idf1=_ratio(2 * ident.idtp, 2 * ident.idtp + ident.idfp + ident.idfn),
        idp=_ratio(ident.idtp, ident.idtp + ident.idfp),
        idr=_ratio(ident.idtp, ident.idtp + ident.idfn),
        idtp=ident.idtp,
        idfp=ident.idfp,
        idfn=ident.idfn,
        track_accuracy=_ratio(int((events.accurate & v3).sum()), n_vehicles_min3),
        id_switches=int(events.switches.sum()),
        fragmentations=int(np.maximum(events.n_tracks - 1, 0).sum()),
        false_tracks=events.false_tracks,
        count_error=n_tracks_min3 - n_vehicles_min3,
        count_error_rel=_ratio(n_tracks_min3 - n_vehicles_min3, n_vehicles_min3),
        speed_mae_mps=speed.mae,
        n_truth_detections=int(det.n_vehicle_det.sum()),
        n_track_detections=int(det.n_track_det.sum()),
        n_false_detections=int((det.vehicle < 0).sum()),
        n_vehicles=int(det.vehicle_ids.size),
        n_tracks=int(det.track_ids.size),
        n_vehicles_min3=n_vehicles_min3,
        n_tracks_min3=n_tracks_min3,
        gate_m=float(gate_m),
        per_vehicle=per_vehicle,
        **mot,
    )


# --------------------------------------------------------------------------- detection level


@dataclass(frozen=True)
class _DetectionFrame:
    """Truth detections as integer codes: vehicle and track index (−1 = none), time rank."""

    vehicle: np.ndarray
    track: np.ndarray
    rank: np.ndarray
    vehicle_ids: np.ndarray
    track_ids: np.ndarray
    n_vehicle_det: np.ndarray
    n_track_det: np.ndarray

    @classmethod
    def build(cls, result: Result, truth: Truth, detections) -> _DetectionFrame:
        td = truth.detections
        n = len(td)
        vehicle, vehicle_ids = _codes(truth.vehicles["vehicle_id"], td["vehicle_id"])

        a = result.assignments
        where = _positions(a["det_id"], td["det_id"])
        if (where < 0).any():
            bad = a["det_id"].to_numpy(dtype=object)[where < 0][0]
            raise ValueError(f"assigned detection {bad!r} is not in the truth")
        k, track_ids = _codes(result.tracks["track_id"], a["track_id"])
        track = np.full(n, -1, dtype=np.int64)
        track[where] = k

        if detections is None:
            rank = np.arange(n, dtype=float)
        else:
            at = _positions(td["det_id"], detections["det_id"])
            if (at < 0).any():
                bad = td["det_id"].to_numpy(dtype=object)[at < 0][0]
                raise ValueError(f"truth detection {bad!r} is not in detections")
            rank = detections["t_on"].to_numpy(dtype=float)[at]
        return cls(
            vehicle=vehicle,
            track=track,
            rank=rank,
            vehicle_ids=vehicle_ids,
            track_ids=track_ids,
            n_vehicle_det=np.bincount(vehicle[vehicle >= 0], minlength=vehicle_ids.size),
            n_track_det=np.bincount(track[track >= 0], minlength=track_ids.size),
        )


def _codes(known: pd.Series, values: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Integer code of each of ``values`` (−1 where empty) over the ids ``known`` ∪ ``values``."""
    values = values.astype("string")
    both = pd.concat([known.astype("string"), values.mask(values.fillna("") == "")])
    codes, uniques = pd.factorize(both.to_numpy(dtype=object, na_value=None), use_na_sentinel=True)
    return codes[len(known) :].astype(np.int64), np.asarray(uniques, dtype=object)


def _positions(keys: pd.Series, table: pd.Series) -> np.ndarray:
    """Row of ``table`` holding each of ``keys`` (−1 where absent)."""
    if len(keys) == len(table) and pd.Index(keys).equals(pd.Index(table)):
        return np.arange(len(keys))  # the common case: both tables list detections alike
    return pd.Index(table.astype("string")).get_indexer(keys.astype("string"))


@dataclass(frozen=True)
class _Identity:
    idtp: int
    idfp: int
    idfn: int
    match: np.ndarray  # matched track per vehicle, −1 none
    shared: np.ndarray  # detections the vehicle shares with its matched track
    pair_vehicle: np.ndarray  # contingency (sparse): vehicle, track, shared count
    pair_track: np.ndarray
    pair_count: np.ndarray


def _identity(det: _DetectionFrame) -> _Identity:
    """Optimal one-to-one vehicle ↔ track matching maximising shared detections."""
    n_v, n_k = det.vehicle_ids.size, det.track_ids.size
    both = (det.vehicle >= 0) & (det.track >= 0)
    codes, count = np.unique(det.vehicle[both] * n_k + det.track[both], return_counts=True)
    pv, pk = np.divmod(codes, max(n_k, 1))
    match = np.full(n_v, -1, dtype=np.int64)
    shared = np.zeros(n_v, dtype=np.int64)
    if codes.size:
        # Real edges outweigh any set of dummies (≤ n_v of weight 1): the optimum maximises shares.
        rows = np.concatenate([pv, np.arange(n_v)])
        cols = np.concatenate([pk, n_k + np.arange(n_v)])
        weight = np.concatenate([count.astype(float) * (n_v + 1), np.ones(n_v)])
        graph = sparse.csr_array((weight, (rows, cols)), shape=(n_v, n_k + n_v))
        row, col = min_weight_full_bipartite_matching(graph, maximize=True)
        real = col < n_k
        match[row[real]] = col[real]
        at = np.searchsorted(codes, row[real] * n_k + col[real])
        shared[row[real]] = count[at]
    idtp = int(shared.sum())
    return _Identity(
        idtp=idtp,
        idfp=int(det.n_track_det.sum()) - idtp,
        idfn=int(det.n_vehicle_det.sum()) - idtp,
        match=match,
        shared=shared,
        pair_vehicle=pv,
        pair_track=pk,
        pair_count=count,
    )


@dataclass(frozen=True)
class _Events:
    switches: np.ndarray  # per vehicle
    n_tracks: np.ndarray  # per vehicle
    accurate: np.ndarray  # per vehicle (bool)
    false_tracks: int


def _changes(det: _DetectionFrame, group: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Rows where ``value`` changes between consecutive detections of one ``group``.

    Over the detections that are both a vehicle's and in a track, each group's (a vehicle's
    or a track's) detections in time order; the row returned is the later detection of each
    changing pair.
    """
    both = np.flatnonzero((det.vehicle >= 0) & (det.track >= 0))
    order = both[np.lexsort((det.rank[both], group[both]))]
    g, v = group[order], value[order]
    change = (g[1:] == g[:-1]) & (v[1:] != v[:-1])
    return order[1:][change]


def _track_events(det: _DetectionFrame, ident: _Identity) -> _Events:
    n_v = det.vehicle_ids.size
    switches = np.bincount(det.vehicle[_changes(det, det.vehicle, det.track)], minlength=n_v)

    matched = ident.match >= 0
    track_size = np.zeros(n_v, dtype=np.int64)
    track_size[matched] = det.n_track_det[ident.match[matched]]
    accurate = (
        matched
        & (ident.shared >= ACCURATE_SHARE * det.n_vehicle_det)
        & (ident.shared >= ACCURATE_SHARE * track_size)
    )
    false_in_track = (det.vehicle < 0) & (det.track >= 0)
    n_false = np.bincount(det.track[false_in_track], minlength=det.track_ids.size)
    return _Events(
        switches=switches,
        n_tracks=np.bincount(ident.pair_vehicle, minlength=n_v),
        accurate=accurate,
        false_tracks=int((n_false > 0.5 * det.n_track_det).sum()),
    )


EVENTS = ("switch", "break", "false")
"""Kinds of :func:`identity_events`, in the order they are reported."""


def identity_events(
    result: Result, truth: Truth, detections: pd.DataFrame, sensors
) -> pd.DataFrame:
    """The detections where a result goes wrong about identity, one row per event.

    Parameters
    ----------
    result : flowtrack.io.Result
        The result's assignments (``det_id, track_id``; empty = judged false) and tracks.
    truth : flowtrack.io.Truth
        Truth detections (and, for the lane of each event, truth trajectories if present).
    detections : DataFrame
        The detections (``det_id, sensor_id, t_on`` s, ``side``): time order and place.
    sensors : DataFrame or flowtrack.layout.Layout
        The layout (``sensor_id, x_m`` m, ``y_m``), to place each detection on the road.

    Returns
    -------
    DataFrame
        ``det_id``, ``t`` (``t_on``, s), ``x_m`` (the sensor's position, m), ``lane``,
        ``event``, ``track_id`` and ``vehicle_id`` (``""`` for none), sorted by ``event`` (in
        :data:`EVENTS` order) then ``t``. Events:

        ``switch``
            A track's detection whose vehicle differs from that of the track's previous
            detection (over the track's detections that belong to a vehicle, in ``t_on``
            order): the track jumped from one vehicle to another.
        ``break``
            A vehicle's detection in a different track from the vehicle's previous detection
            in a track: the vehicle's track broke here. Their number is
            :attr:`Scores.id_switches` (which counts, per vehicle, these track changes);
            :attr:`Scores.fragmentations` counts distinct tracks instead, so it is at most
            this number.
        ``false``
            A detection that belongs to no vehicle (truth kind ``false``) put in a track.

        ``lane`` is the true vehicle's lane at ``t`` (its last truth trajectory row at or
        before ``t``) when truth trajectories cover it, otherwise the lane the detection's
        line and side point to (:meth:`flowtrack.layout.Layout.apparent_lane`).
    """
    from flowtrack.layout import Layout

    layout = sensors if isinstance(sensors, Layout) else Layout.from_frame(sensors)
    det = _DetectionFrame.build(result, truth, detections)
    rows = [
        _changes(det, det.track, det.vehicle),
        _changes(det, det.vehicle, det.track),
        np.flatnonzero((det.vehicle < 0) & (det.track >= 0)),
    ]
    kind = np.repeat(np.array(EVENTS, dtype=object), [r.size for r in rows])
    rows = np.concatenate(rows)
    at = _positions(truth.detections["det_id"], detections["det_id"])[rows]
    sensor = layout.index_of(detections["sensor_id"].to_numpy()[at])
    t = detections["t_on"].to_numpy(dtype=float)[at]
    lane = layout.apparent_lane(sensor, detections["side"].to_numpy()[at]).astype(np.int64)
    vehicle = det.vehicle[rows]
    tt = truth.trajectories
    if tt is not None and len(tt) and rows.size:
        g = pd.Index(det.vehicle_ids).get_indexer(tt["vehicle_id"].to_numpy(dtype=object))
        order = _sorted_by_group(g, tt["t"].to_numpy(dtype=float))
        left, _, _, inside = _bracket(g[order], tt["t"].to_numpy(dtype=float)[order], vehicle, t)
        known = inside & (vehicle >= 0)
        lane[known] = tt["lane"].to_numpy(dtype=np.int64)[order][left[known]]
    events = pd.DataFrame(
        {
            "det_id": truth.detections["det_id"].to_numpy(dtype=object)[rows],
            "t": t,
            "x_m": layout.x_m[sensor].astype(float),
            "lane": lane,
            "event": kind,
            "track_id": names_at(det.track_ids, det.track[rows]),
            "vehicle_id": names_at(det.vehicle_ids, vehicle),
        }
    )
    rank = events["event"].map({e: i for i, e in enumerate(EVENTS)})
    order = np.lexsort((events["t"].to_numpy(), rank.to_numpy()))
    return events.iloc[order].reset_index(drop=True)


# --------------------------------------------------------------------------- interpolation


def _sorted_by_group(group: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.lexsort((t, group))


def _bracket(group: np.ndarray, t: np.ndarray, q_group: np.ndarray, q_t: np.ndarray):
    """Locate queries among rows sorted by (group, t) for linear interpolation.

    Returns ``left`` and ``right`` (the rows around each query), the weight of ``right`` and
    ``inside`` (the query lies within its group's first and last time; elsewhere the other
    outputs are meaningless).
    """
    n, m = group.size, q_group.size
    if n == 0:
        zero = np.zeros(m, dtype=np.int64)
        return zero, zero, np.zeros(m), np.zeros(m, dtype=bool)
    is_query = np.concatenate([np.zeros(n, dtype=bool), np.ones(m, dtype=bool)])
    # Rows sort before queries at equal (group, t), so a query's count of rows seen so far
    # points at the last row at or before it.
    order = np.lexsort((is_query, np.concatenate([t, q_t]), np.concatenate([group, q_group])))
    rows_seen = np.cumsum(~is_query[order])
    at_query = is_query[order]
    left = np.empty(m, dtype=np.int64)
    left[order[at_query] - n] = rows_seen[at_query] - 1
    started = left >= 0
    left = np.maximum(left, 0)
    right = np.minimum(left + 1, n - 1)
    same_left = started & (group[left] == q_group)
    has_right = same_left & (left + 1 < n) & (group[right] == q_group)
    inside = has_right | (same_left & (t[left] == q_t))
    dt = t[right] - t[left]
    w = np.divide(q_t - t[left], dt, out=np.zeros(m), where=has_right & (dt > 0))
    return left, right, w, inside


def _interp(values: np.ndarray, left, right, w) -> np.ndarray:
    return values[left] * (1.0 - w) + values[right] * w


# --------------------------------------------------------------------------- speed


@dataclass(frozen=True)
class _Speed:
    mae: float
    per_vehicle: np.ndarray


def _speed_errors(det, ident, trajectories, truth_traj) -> _Speed:
    n_v = det.vehicle_ids.size
    if truth_traj is None or len(truth_traj) == 0 or not (ident.match >= 0).any():
        return _Speed(math.nan, np.full(n_v, math.nan))
    vehicle_of_track = np.full(det.track_ids.size, -1, dtype=np.int64)
    vehicle_of_track[ident.match[ident.match >= 0]] = np.flatnonzero(ident.match >= 0)
    k = pd.Index(det.track_ids).get_indexer(trajectories["track_id"].to_numpy(dtype=object))
    v = np.where(k >= 0, vehicle_of_track[np.maximum(k, 0)], -1)
    keep = v >= 0
    q_v, q_t = v[keep], trajectories["t"].to_numpy(dtype=float)[keep]
    speed = trajectories["speed_mps"].to_numpy(dtype=float)[keep]

    g = pd.Index(det.vehicle_ids).get_indexer(truth_traj["vehicle_id"].to_numpy(dtype=object))
    tt = truth_traj["t"].to_numpy(dtype=float)
    order = _sorted_by_group(g, tt)
    g, tt = g[order], tt[order]
    ts = truth_traj["speed_mps"].to_numpy(dtype=float)[order]
    left, right, w, inside = _bracket(g, tt, q_v, q_t)
    err = np.abs(speed - _interp(ts, left, right, w))[inside]
    q_v = q_v[inside]
    if not err.size:
        return _Speed(math.nan, np.full(n_v, math.nan))
    total = np.bincount(q_v, weights=err, minlength=n_v)
    count = np.bincount(q_v, minlength=n_v)
    per = np.divide(total, count, out=np.full(n_v, math.nan), where=count > 0)
    return _Speed(float(err.mean()), per)


# --------------------------------------------------------------------------- position level


@dataclass(frozen=True)
class _Samples:
    """Positions on the 1 Hz grid: id (0..n_ids−1), second, lane, x (metres)."""

    ident: np.ndarray
    second: np.ndarray
    lane: np.ndarray
    x: np.ndarray
    n_ids: int


def _sample_1hz(frame: pd.DataFrame, id_column: str, x_range) -> _Samples:
    """Interpolate each id's ``x_m`` at the integer seconds within its time span.

    The lane of a sample is the lane of the row at or before it; samples outside
    ``x_range`` (metres, or ``None`` for no limit) are dropped.
    """
    codes, uniques = pd.factorize(frame[id_column])
    t = frame["t"].to_numpy(dtype=float)
    order = _sorted_by_group(codes, t)
    codes, t = codes[order], t[order]
    x = frame["x_m"].to_numpy(dtype=float)[order]
    lane = frame["lane"].to_numpy(dtype=np.int64)[order]
    n_ids = len(uniques)
    if not codes.size:
        return _Samples(*(np.zeros(0, dtype=d) for d in (np.int64, np.int64, np.int64, float)), 0)
    starts = np.searchsorted(codes, np.arange(n_ids))
    ends = np.searchsorted(codes, np.arange(n_ids), side="right") - 1
    first, last = np.ceil(t[starts]), np.floor(t[ends])
    count = np.maximum(last - first + 1, 0).astype(np.int64)
    q_id = np.repeat(np.arange(n_ids), count)
    offset = np.arange(q_id.size) - np.repeat(np.cumsum(count) - count, count)
    q_t = np.repeat(first, count) + offset
    left, right, w, inside = _bracket(codes, t, q_id, q_t)
    q_x = _interp(x, left, right, w)
    keep = inside
    if x_range is not None:
        keep &= (q_x >= x_range[0]) & (q_x <= x_range[1])
    return _Samples(q_id[keep], q_t[keep].astype(np.int64), lane[left][keep], q_x[keep], n_ids)


_MOT_UNDEFINED = dict.fromkeys(
    ("mota", "motp_m", "mot_id_switches", "pos_idf1", "hota", "deta", "assa"), math.nan
)


def _position_metrics(trajectories, truth_traj, gate_m, sensors) -> dict:
    """The position-level fields of :class:`Scores` (TrackEval CLEAR, Identity, HOTA)."""
    counts = {"n_truth_samples": 0, "n_track_samples": 0, "mot_split_ids": 0}
    if truth_traj is None:
        return _MOT_UNDEFINED | counts
    x_range = None
    if sensors is not None and len(sensors):
        xs = sensors["x_m"].to_numpy(dtype=float)
        x_range = (xs.min(), xs.max())
    gt = _sample_1hz(truth_traj, "vehicle_id", x_range)
    tr = _sample_1hz(trajectories, "track_id", x_range)
    counts.update(n_truth_samples=int(gt.second.size), n_track_samples=int(tr.second.size))
    if not gt.second.size:
        return _MOT_UNDEFINED | counts

    from trackeval.metrics import CLEAR, HOTA, Identity

    quiet = {"PRINT_CONFIG": False}
    clear, identity, hota = CLEAR(quiet), Identity(quiet), HOTA()
    pairs = _close_pairs(gt, tr, gate_m)
    eg, et = gt.ident[pairs[0]], tr.ident[pairs[1]]
    strong = pairs[2] >= 0.5 - 1e-12
    # CLEAR and Identity only link pairs within the gate, HOTA any pair of positive similarity.
    seq_strong, split_strong = _sequence_labels(gt, tr, eg[strong], et[strong])
    seq_any, split_any = _sequence_labels(gt, tr, eg, et)
    data = _trackeval_data(gt, tr, seq_strong, pairs)
    res_clear = clear.combine_sequences(dict(enumerate(map(clear.eval_sequence, data))))
    res_id = identity.combine_sequences(dict(enumerate(map(identity.eval_sequence, data))))
    if not np.array_equal(seq_any, seq_strong):
        data = _trackeval_data(gt, tr, seq_any, pairs)
    res_hota = hota.combine_sequences(dict(enumerate(map(hota.eval_sequence, data))))
    matched = res_clear["CLR_TP"] > 0
    return counts | dict(
        mota=float(res_clear["MOTA"]),
        motp_m=float(2 * gate_m * (1 - res_clear["MOTP"])) if matched else math.nan,
        mot_id_switches=float(res_clear["IDSW"]),
        pos_idf1=float(res_id["IDF1"]),
        hota=float(np.mean(res_hota["HOTA"])),
        deta=float(np.mean(res_hota["DetA"])),
        assa=float(np.mean(res_hota["AssA"])),
        mot_split_ids=max(split_strong, split_any),
    )


def _close_pairs(gt: _Samples, tr: _Samples, gate_m: float):
    """Truth/track sample pairs at one second in one lane closer than 2·gate (similarity > 0).

    Returns the truth sample, track sample and similarity of each pair.
    """
    if not tr.second.size:
        return (np.zeros(0, dtype=np.int64),) * 2 + (np.zeros(0),)
    reach = 2.0 * gate_m
    lane_lo = min(gt.lane.min(), tr.lane.min())
    n_lane = max(gt.lane.max(), tr.lane.max()) - lane_lo + 1
    t0 = min(gt.second.min(), tr.second.min())
    x0 = min(gt.x.min(), tr.x.min())
    span = max(gt.x.max(), tr.x.max()) - x0 + 2 * reach + 1.0

    # One sorted key per (second, lane) cell, x inside it: a cell is wider than any reach.
    def key(s: _Samples):
        return ((s.second - t0) * n_lane + (s.lane - lane_lo)) * span + (s.x - x0)

    k_tr = key(tr)
    order = np.argsort(k_tr, kind="stable")
    k_tr = k_tr[order]
    k_gt = key(gt)
    lo = np.searchsorted(k_tr, k_gt - reach, side="right")
    hi = np.searchsorted(k_tr, k_gt + reach, side="left")
    n = hi - lo
    gi = np.repeat(np.arange(gt.second.size), n)
    ti = order[np.repeat(lo, n) + np.arange(gi.size) - np.repeat(np.cumsum(n) - n, n)]
    sim = np.maximum(0.0, 1.0 - np.abs(gt.x[gi] - tr.x[ti]) / reach)
    # Keys this large lose sub-millimetre precision; drop pairs the rounding let in.
    ok = (gt.second[gi] == tr.second[ti]) & (gt.lane[gi] == tr.lane[ti]) & (sim > 0)
    return gi[ok], ti[ok], sim[ok]


def _sequence_labels(gt: _Samples, tr: _Samples, edge_gt, edge_tr) -> tuple[np.ndarray, int]:
    """TrackEval sequence of every sample (truth samples first, then track samples).

    Sequences are connected components of the truth–track link graph, cut into time
    windows where a component has more than ``MAX_SEQUENCE_IDS`` ids and packed in time
    order up to about that many ids. Also returns the number of ids cut by a window.
    """
    n_g = gt.n_ids
    n = n_g + tr.n_ids
    graph = sparse.coo_array((np.ones(edge_gt.size), (edge_gt, n_g + edge_tr)), shape=(n, n))
    _, label = connected_components(graph.tocsr(), directed=False)
    node = np.concatenate([gt.ident, n_g + tr.ident])
    second = np.concatenate([gt.second, tr.second])
    comp = label[node]

    size = np.bincount(label)
    c_first = np.full(size.size, np.iinfo(np.int64).max)
    c_last = np.full(size.size, np.iinfo(np.int64).min)
    np.minimum.at(c_first, comp, second)
    np.maximum.at(c_last, comp, second)
    n_win = -(-size // MAX_SEQUENCE_IDS)
    win_len = np.maximum(1, -(-(c_last - c_first + 1) // np.maximum(n_win, 1)))
    window = (second - c_first[comp]) // win_len[comp]

    w_lo = np.full(n, np.iinfo(np.int64).max)
    w_hi = np.full(n, -1)
    np.minimum.at(w_lo, node, window)
    np.maximum.at(w_hi, node, window)
    n_split = int((w_hi > w_lo).sum())

    _, piece = np.unique(comp * (int(window.max()) + 1) + window, return_inverse=True)
    n_piece = int(piece.max()) + 1
    piece_first = np.full(n_piece, np.iinfo(np.int64).max)
    np.minimum.at(piece_first, piece, second)
    ids_in_piece = np.bincount(np.unique(piece * n + node) // n, minlength=n_piece)
    by_time = np.argsort(piece_first, kind="stable")
    before = np.cumsum(ids_in_piece[by_time]) - ids_in_piece[by_time]
    seq_of_piece = np.empty(n_piece, dtype=np.int64)
    seq_of_piece[by_time] = before // MAX_SEQUENCE_IDS
    return seq_of_piece[piece], n_split


def _trackeval_data(gt: _Samples, tr: _Samples, seq: np.ndarray, pairs) -> list[dict]:
    """TrackEval's per-sequence ``data`` dicts from sequence labels and the close pairs."""
    n_s = int(seq.max()) + 1
    n_gt = gt.second.size
    is_tr = np.concatenate([np.zeros(n_gt, bool), np.ones(tr.second.size, bool)])
    node = np.concatenate([gt.ident, tr.ident])
    second = np.concatenate([gt.second, tr.second])

    # Local ids 0..n−1 per (sequence, truth|track), in order of the global ids.
    width = max(gt.n_ids, tr.n_ids)
    group = seq * 2 + is_tr
    keys, inverse = np.unique(group * width + node, return_inverse=True)
    key_group = keys // width
    local = inverse - np.searchsorted(key_group, key_group)[inverse]
    n_ids = np.bincount(key_group, minlength=2 * n_s).reshape(n_s, 2)
    n_dets = np.bincount(group, minlength=2 * n_s).reshape(n_s, 2)

    # Blocks of one (sequence, second): truth samples first, then track samples.
    order = np.lexsort((is_tr, second, seq))
    position = np.empty_like(order)
    position[order] = np.arange(order.size)
    s_seq, s_second, s_tr = seq[order], second[order], is_tr[order]
    starts = np.flatnonzero(
        np.concatenate([[True], (np.diff(s_seq) != 0) | (np.diff(s_second) != 0)])
    )
    ends = np.append(starts[1:], order.size)
    cuts = starts + np.add.reduceat((~s_tr).astype(np.int64), starts)
    block = np.repeat(np.arange(starts.size), ends - starts)

    # Similarities are zero except at the close pairs that fall in one block.
    pg, pt = position[pairs[0]], position[n_gt + pairs[1]]
    same = block[pg] == block[pt]
    pb, pg, pt, sim = block[pg[same]], pg[same], pt[same], pairs[2][same]
    by_block = np.argsort(pb, kind="stable")
    pb, row, col, sim = pb[by_block], pg[by_block], pt[by_block], sim[by_block]
    row -= starts[pb]
    col -= cuts[pb]
    p_start = np.searchsorted(pb, np.arange(starts.size + 1))

    data = [
        {
            "num_timesteps": 0,
            "num_gt_ids": int(n_ids[s, 0]),
            "num_tracker_ids": int(n_ids[s, 1]),
            "num_gt_dets": int(n_dets[s, 0]),
            "num_tracker_dets": int(n_dets[s, 1]),
            "gt_ids": [],
            "tracker_ids": [],
            "similarity_scores": [],
        }
        for s in range(n_s)
    ]
    s_local = local[order]
    for i, (a, c, b) in enumerate(zip(starts.tolist(), cuts.tolist(), ends.tolist(), strict=True)):
        d = data[s_seq[a]]
        d["num_timesteps"] += 1
        d["gt_ids"].append(s_local[a:c])
        d["tracker_ids"].append(s_local[c:b])
        matrix = np.zeros((c - a, b - c))
        p, q = p_start[i], p_start[i + 1]
        matrix[row[p:q], col[p:q]] = sim[p:q]
        d["similarity_scores"].append(matrix)
    return data
