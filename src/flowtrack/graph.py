r"""The time-space graph of a set of detections, as a min-cost circulation.

Construction
------------
Nodes. Node 0 is the source, node 1 the sink; detection ``i`` (its row in the input) is split
into an *in* node ``2 + 2 i`` and an *out* node ``3 + 2 i``.

Edges, in this order (so that the first ``3 n`` edges are addressed by detection index):

- ``DETECTION`` ``in_i → out_i``, capacity 1, cost 0: each detection is in at most one
  vehicle. Calling a detection real is rewarded on the edge that enters it, whose score is a
  log ratio against the detection being false (:mod:`flowtrack.costs`).
- ``ENTRY`` ``source → in_i`` (edges ``n .. 2n−1``), cost ``−costs.entry_loglik``: the better of
  a track that starts at the road's start or the window's start, after the sensors of its lane
  it would have passed inside the window went undetected, and a track that starts anywhere
  (a break, ``p_break``). A *carried* detection (``build_graph(carried=...)``), where a track
  decided in an earlier window goes on, has a forced entry instead and no link into it.
- ``EXIT`` ``out_i → sink`` (edges ``2n .. 3n−1``), cost ``−costs.exit_loglik``, the same at the
  road's end and the window's end.
- ``LINK`` ``out_i → in_j``: detection ``j`` can follow ``i`` in one vehicle. Along each lane's
  sensor sequence (:meth:`Layout.lane_sensors`, both lines bounding the lane ordered by
  ``(x, line)``), from every sensor to the next ``max_skip + 1`` sensors; a hop over ``k``
  sensors carries ``k`` missed detections (``k · log p_l`` in the score). The sequence holds the
  next cross-section and the other line of the same lane, for co-located and staggered lines
  alike. An inner line belongs to two lanes' sequences; a pair of its sensors reached through
  both keeps the smaller miss count, and the lane term of the score (the source's side reading
  against the target's) decides which lane the vehicle is in.
- ``LANE_CHANGE`` ``out_i → in_j`` from a sensor on one lane's outer line to the other outer
  line of the adjacent lane (line ``k`` to ``k + 2`` and back): a vehicle that changed lanes
  while the shared line missed it. Its miss count is the shared-line sensors passed (strictly
  between the two in ``(x, line)`` order) plus the fewer of the source line's and target
  line's sensors strictly between them in ``x`` — the misses of crossing just after the source
  or just before the target, exact for evenly spaced lines. Changes seen by the shared line
  are ``LINK`` edges through it.
- ``RETURN`` ``sink → source``, the last edge, capacity ``n``, cost 0. It closes every track into
  a cycle, so the solver picks the number of vehicles: a track is taken when its cycle has a
  negative cost. No flow amount is guessed, and a track whose best path has positive cost is
  simply not taken.

Every link goes from a lower to a higher sensor rank in ``(x, line)`` order, so the graph
without the return arc is acyclic: a circulation decomposes into source → sink tracks only,
and two co-located detections can never form a phantom loop. A link is admitted only when
``dt`` is inside :func:`costs.travel_time_bounds` (speed 0.3–45 m/s; for a zero-length hop
between two lines of one cross-section, ±4 timing sigmas either way).

Missing detections. The paper's one missed-detection node per sensor, of unlimited capacity,
lets two vehicles entering it leave with their identities swapped, and its outgoing costs
cannot depend on who came in. Here a miss is not a node: a skip edge joins the two detections
directly and its cost is computed from that pair. Every node but the source and the sink
carries at most one unit (capacity-1 detection arcs), so a track is the unique chain of edges
through its detections and each edge is priced for the vehicle that uses it.

Pruning, exact. A link ``i → j`` that scores no more than ending a track at ``i`` and starting
one at ``j`` (``ℓ_link ≤ ℓ_exit(i) + ℓ_entry(j)``) is never in an optimal circulation:
replacing it by the exit and the entry keeps the flow feasible and costs less. Before scoring,
the candidate window of target times is cut to where the time term can still beat that bound
given the largest possible lane, signature and detect terms, and candidates are found with
:func:`numpy.searchsorted` on each sensor's sorted times — never a loop over pairs. A target
that may be a merged report (another vehicle's field began it, :func:`costs.merged_shift`) is
found the same way on the sensor's sorted end times, and its link mixes in the reading that
the report's start is a satellite of another vehicle once the null densities are known
(:meth:`ScoredLinks.total`).

Predictions. Edge scores come from :func:`costs.link_loglik` with the prediction of a
:class:`LinkPredictor`; the default :class:`DetectionPrior` predicts from the source detection
alone (travel time at :func:`features.local_speed`, its own occupancy and strength, its side
reading's lane distribution). A predictor built from each track's Kalman/RTS state can re-cost
the same edges (:func:`link_scores`, :meth:`FlowGraph.with_costs`). One made from a solution
(:class:`flowtrack.predictors.TrackPredictor`) also names each source's next detection in its
track (:func:`successor`): that link gains ``LinkModel.keep_nats``, and its source's candidate
window reaches as much further, so the pruning stays exact.

Integer costs. The network solvers need integers: ``cost_int = round(cost / 1e-3 nat) · 2¹⁶ +
h(tail, head)`` with ``h`` a hash of the edge in ``[0, 2¹⁶)``, so ties within the 1e-3 nat
resolution are broken the same way by every solver and every run.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import IntEnum
from typing import Protocol

import numpy as np
import pandas as pd

from flowtrack import costs, satellites
from flowtrack._arrays import ragged_arange
from flowtrack.costs import LinkModel
from flowtrack.features import detection_features, local_speed
from flowtrack.layout import Layout

SOURCE, SINK = 0, 1
"""Node ids of the source and the sink."""

COST_RESOLUTION_NATS = 1e-3
"""Resolution of the integer costs, nats: costs closer than this are ties broken by hash."""

TIE_BREAK_LEVELS = 1 << 16
"""Integer cost units per resolution step; the tie-breaking hash lies in ``[0, 2¹⁶)``."""

MAX_SKIP_LIMIT = 8
"""Largest ``max_skip`` accepted (``n_missed`` is stored as int8)."""

_CHUNK = 1 << 18
"""Links scored at once (bounds the build's working memory)."""

_QUERY_CHUNK = 1 << 16
"""Source detections searched at once."""


class EdgeKind(IntEnum):
    """What an edge of a :class:`FlowGraph` stands for."""

    DETECTION = 0
    ENTRY = 1
    EXIT = 2
    LINK = 3
    LANE_CHANGE = 4
    RETURN = 5


# --------------------------------------------------------------------------- predictions


class LinkPredictor(Protocol):
    """What is predicted about the vehicle leaving a source detection (see :class:`DetectionPrior`).

    ``source`` arguments are detection indices (rows of the features).
    """

    speed_mps: np.ndarray
    """Speed at each detection, m/s: how far a vehicle gets between a window edge and it."""

    def travel(self, source: np.ndarray, dx_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted travel time (s) over ``dx_m`` metres from ``source`` and its variance (s²).

        A predictor may also offer ``travel_parts(source, dx_m)``: the same and a second
        Gaussian part of the travel-time density (see :func:`travel_parts`)."""

    def lane_prob(self, source: np.ndarray) -> np.ndarray:
        """Lane distribution at ``source``, shape (n, n_lanes)."""

    def signature(
        self, source: np.ndarray, target: np.ndarray, same_line: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Predicted log occupancy, its variance, log strength and its variance at the target,
        and whether that strength comes from a reading on the target's own line (``same_line``
        passed through when the prediction is the source's own reading).

        May use the target's detection (not its signature) but not its time: the candidate
        search has already used the travel prediction. The occupancy prediction may not
        depend on the target either: the search for merged targets uses it.
        """

    # A predictor made from a solution may also offer ``successor(source)``: see
    # :func:`successor`.


class DetectionPrior:
    """Predictions from the source detection alone, before any track is known.

    Travel time at the local traffic speed (:func:`features.local_speed` of the occupancy
    speeds) with the model's ``speed_cv``; occupancy and strength as the source's own (the
    source's timing quantisation added to the occupancy variance); the lane distribution of
    the source's line and side reading (:func:`costs.detection_lane_prob`).

    Parameters
    ----------
    features : DataFrame
        :func:`features.detection_features` of the detections.
    layout : Layout
    model : LinkModel
    speed_mps : array, optional
        Speed prior per detection (m/s); :func:`features.local_speed` if omitted.
    """

    def __init__(self, features: pd.DataFrame, layout: Layout, model: LinkModel, speed_mps=None):
        self.model = model
        if speed_mps is None:
            speed_mps = local_speed(features, v_min_mps=model.v_min_mps, v_max_mps=model.v_max_mps)
        self.speed_mps = np.asarray(speed_mps, dtype=float)
        occupancy = features["occupancy_s"].to_numpy(dtype=float)
        self._log_occ = np.log(occupancy)
        self._occ_var = 2.0 * model.sigma_time_s**2 / occupancy**2
        self._log_strength = features["log_strength"].to_numpy(dtype=float)
        self._lane_prob = costs.detection_lane_prob(
            model, layout, features["line"].to_numpy(), features["side"].to_numpy()
        )

    def travel(self, source, dx_m):
        """Travel time (s) over ``dx_m`` at the source's local speed, and its variance (s²)."""
        return costs.travel_prediction(self.model, dx_m, self.speed_mps[source])

    def lane_prob(self, source):
        """The source's side-reading lane distribution, (n, n_lanes)."""
        return self._lane_prob[source]

    def signature(self, source, target, same_line):
        """The source's log occupancy and log strength (the same at the target), variances."""
        zero = np.zeros(np.shape(source))
        log_occ, occ_var = self._log_occ[source], self._occ_var[source]
        return log_occ, occ_var, self._log_strength[source], zero, np.asarray(same_line)


def travel_parts(predictor: LinkPredictor, source: np.ndarray, dx_m: np.ndarray):
    """The predictor's travel time (s) and variance (s²), and the second part of its
    travel-time density where it has one (its ``travel_parts``): (mean s, variance s², log
    weight; −inf where none), else None. :func:`costs.link_loglik` mixes the two."""
    method = getattr(predictor, "travel_parts", None)
    if method is None:
        return (*predictor.travel(source, dx_m), None)
    mean, var, other = method(source, dx_m)
    if other is not None and np.any(other[2] > 0):
        raise ValueError("travel_parts: a log weight above 0 (a weight above 1)")
    return mean, var, other


def successor(predictor: LinkPredictor, source: np.ndarray) -> np.ndarray | None:
    """The predictor's ``successor(source)`` where it has one, else None: for a predictor made
    from a solution (:class:`flowtrack.predictors.TrackPredictor`), the detection after each
    source in its track (−1: none), whose link gains ``LinkModel.keep_nats``."""
    method = getattr(predictor, "successor", None)
    return None if method is None else method(source)


def link_scores(
    model: LinkModel,
    features: pd.DataFrame,
    predictor: LinkPredictor,
    source: np.ndarray,
    target: np.ndarray,
    n_missed: np.ndarray,
    log_null_density: np.ndarray | None = None,
    travel: tuple[np.ndarray, np.ndarray] | None = None,
    split: tuple[np.ndarray, np.ndarray] | None = None,
) -> pd.DataFrame:
    """Score of each candidate link ``source[e] → target[e]`` (nats, :func:`costs.link_loglik`).

    Parameters
    ----------
    features : DataFrame
        :func:`features.detection_features`; ``source``/``target`` index its rows.
    predictor : LinkPredictor
    n_missed : array of int
        Sensors missed between the two detections.
    log_null_density : array (n_detections,), optional
        Each detection's log density as false or another vehicle's satellite
        (:func:`detection_null_density`); ``log λ_f`` if omitted. ``total`` then lacks the
        ``fused`` reading, which needs the null's satellite part: pass zeros and mix with
        :func:`costs.with_fused` for the complete ratio.
    travel : tuple, optional
        :func:`travel_parts` of the links if computed already.
    split : (array, array), optional
        Each detection's :func:`flowtrack.satellites.split_occupancy` (s, log probability),
        so that a target that begins a split event is scored by the whole event's occupancy
        too; computed here if omitted.

    Returns
    -------
    DataFrame
        The columns of :func:`costs.link_loglik`, one row per link.
    """
    x = features["x_m"].to_numpy()
    line = features["line"].to_numpy()
    t_on = features["t_on"].to_numpy()
    dx = x[target] - x[source]
    same_line = line[source] == line[target]
    mean, var, other = travel_parts(predictor, source, dx) if travel is None else travel
    log_occ, occ_var, log_strength, strength_var, same_line = predictor.signature(
        source, target, same_line
    )
    joined, log_weight = satellites.split_occupancy(model, features) if split is None else split
    return costs.link_loglik(
        model,
        dt_s=t_on[target] - t_on[source],
        mean_s=mean,
        var_s2=var,
        source_lane_prob=predictor.lane_prob(source),
        line=line[target],
        side=features["side"].to_numpy()[target],
        dx_m=dx,
        n_missed=n_missed,
        occupancy_s=features["occupancy_s"].to_numpy()[target],
        predicted_log_occupancy=log_occ,
        log_strength=features["log_strength"].to_numpy()[target],
        predicted_log_strength=log_strength,
        same_line=same_line,
        occupancy_var=occ_var,
        strength_var=strength_var,
        speed_mps=predictor.speed_mps[source],
        source_log_strength=features["log_strength"].to_numpy()[source],
        log_null_density=None if log_null_density is None else log_null_density[target],
        split_occupancy_s=joined[target],
        split_log_weight=log_weight[target],
        alternative=other,
    )


def _max_signature_loglik(model: LinkModel) -> float:
    """Upper bound of lane + occupancy + strength terms of any link (nats)."""
    read = 1.0 - model.p_side_error - model.p_side_unknown
    lane = np.log(max(1.0, read / (0.5 * (1.0 - model.p_side_unknown))))
    occ = 0.5 * np.log(max(1.0, model.sigma_log_occupancy_any**2 / model.sigma_log_occupancy**2))
    tight = min(model.sigma_log_strength_same, model.sigma_log_strength_other)
    strength = 0.5 * np.log(max(1.0, model.sigma_log_strength_any**2 / tight**2))
    return float(lane + occ + strength)


# --------------------------------------------------------------------------- integer costs


def _edge_hash(tail: np.ndarray, head: np.ndarray) -> np.ndarray:
    """splitmix64 of the edge's end nodes, in ``[0, TIE_BREAK_LEVELS)``."""
    z = tail.astype(np.uint64) << np.uint64(32)
    z |= head.astype(np.uint64)
    z += np.uint64(0x9E3779B97F4A7C15)
    for shift, factor in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):
        z ^= z >> np.uint64(shift)
        z *= np.uint64(factor)
    z ^= z >> np.uint64(31)
    z >>= np.uint64(48)
    return z.view(np.int64)


def integer_costs(cost: np.ndarray, tail: np.ndarray, head: np.ndarray) -> np.ndarray:
    """Integer edge costs for the network solvers, int64.

    ``round(cost / COST_RESOLUTION_NATS) · TIE_BREAK_LEVELS + hash(tail, head)``: the hash is
    below one resolution step, so it only orders solutions whose costs tie at 1e-3 nats, and it
    orders them the same way in every solver and every run.
    """
    out = np.rint(np.asarray(cost, dtype=float) / COST_RESOLUTION_NATS).astype(np.int64)
    out *= TIE_BREAK_LEVELS
    out += _edge_hash(np.asarray(tail), np.asarray(head))
    return out


# --------------------------------------------------------------------------- the graph


@dataclass(frozen=True)
class FlowGraph:
    """The time-space graph as plain arrays (see the module docstring for its construction).

    Attributes
    ----------
    n_detections : int
        Detections ``n``; node ``2 + 2 i`` is detection ``i``'s in node, ``3 + 2 i`` its out node.
    tail, head : int32 arrays (n_edges,)
        Edge end nodes.
    capacity : int32 array (n_edges,)
    cost : float64 array (n_edges,)
        Edge cost, nats (``−loglik``).
    cost_int : int64 array (n_edges,)
        :func:`integer_costs` of ``cost``, what the solvers minimise.
    kind : int8 array (n_edges,)
        :class:`EdgeKind` of each edge.
    n_missed : int8 array (n_edges,)
        Sensors missed on the edge (links: between the detections; entries: before the first
        detection; exits: after the last one).
    target_lane : int8 array (n_edges,)
        Lane the vehicle is in at a link's target (−1 for other edges).
    window : (float, float)
        Start and end of the time window, s.
    max_skip : int
        Most sensors a link may skip.
    """

    n_detections: int
    tail: np.ndarray
    head: np.ndarray
    capacity: np.ndarray
    cost: np.ndarray
    cost_int: np.ndarray
    kind: np.ndarray
    n_missed: np.ndarray
    target_lane: np.ndarray
    window: tuple[float, float]
    max_skip: int

    @property
    def n_nodes(self) -> int:
        return 2 + 2 * self.n_detections

    @property
    def n_edges(self) -> int:
        return int(self.tail.size)

    @property
    def nbytes(self) -> int:
        """Memory held by the edge arrays, bytes."""
        arrays = (self.tail, self.head, self.capacity, self.cost, self.cost_int, self.kind)
        return int(sum(a.nbytes for a in (*arrays, self.n_missed, self.target_lane)))

    def node_detection(self, node: np.ndarray) -> np.ndarray:
        """Detection of each node (int32), −1 for the source and the sink."""
        node = np.asarray(node)
        return np.where(node >= 2, (node - 2) >> 1, -1).astype(np.int32)

    def links(self) -> np.ndarray:
        """Indices of the ``LINK`` and ``LANE_CHANGE`` edges."""
        return np.flatnonzero((self.kind == EdgeKind.LINK) | (self.kind == EdgeKind.LANE_CHANGE))

    def with_costs(self, cost: np.ndarray) -> FlowGraph:
        """The same graph with new edge costs (nats), e.g. links re-scored from track states."""
        cost = np.asarray(cost, dtype=float)
        if cost.shape != self.cost.shape:
            raise ValueError(f"need {self.n_edges} costs, got {cost.shape}")
        return replace(self, cost=cost, cost_int=integer_costs(cost, self.tail, self.head))

    def summary(self) -> dict[str, int]:
        """Edge counts per kind and the memory of the arrays (bytes)."""
        counts = np.bincount(self.kind, minlength=len(EdgeKind))
        out = {k.name.lower(): int(counts[k]) for k in EdgeKind}
        return {"nodes": self.n_nodes, "edges": self.n_edges, **out, "bytes": self.nbytes}


def _sensor_rank(layout: Layout) -> np.ndarray:
    """Position of each sensor in the road's ``(x, line)`` order."""
    order = np.lexsort((layout.line, layout.x_m))
    rank = np.empty(layout.n_sensors, dtype=np.int64)
    rank[order] = np.arange(layout.n_sensors)
    return rank


def sensor_pairs(layout: Layout, max_skip: int) -> pd.DataFrame:
    """Ordered sensor pairs a vehicle can be detected at consecutively.

    Parameters
    ----------
    layout : Layout
    max_skip : int
        Most sensors missed in between.

    Returns
    -------
    DataFrame
        ``a``, ``b`` (layout rows, int64), ``n_missed`` (int) and ``kind`` (:class:`EdgeKind`
        ``LINK`` or ``LANE_CHANGE``), one row per pair, sorted by ``(a, b)``. ``rank(a) <
        rank(b)`` in ``(x, line)`` order always.
    """
    rank = _sensor_rank(layout)
    parts = []
    for lane in range(layout.n_lanes):
        seq = layout.lane_sensors(lane)
        for skip in range(max_skip + 1):
            a, b = seq[: seq.size - skip - 1], seq[skip + 1 :]
            parts.append((a, b, np.full(a.size, skip), EdgeKind.LINK))
    by_rank = np.argsort(rank)
    line_sorted = layout.line[by_rank]
    for lane in range(layout.n_lanes - 1):
        # Outer lines of lanes `lane` and `lane + 1`, and the line they share.
        lines = {j: by_rank[line_sorted == j] for j in (lane, lane + 1, lane + 2)}
        shared_rank = rank[lines[lane + 1]]
        for src_line, dst_line in ((lane, lane + 2), (lane + 2, lane)):
            src, dst = lines[src_line], lines[dst_line]
            first = np.searchsorted(rank[dst], rank[src], side="right")
            for offset in range(max_skip + 1):
                pos = first + offset
                keep = pos < dst.size
                a, b = src[keep], dst[pos[keep]]
                shared = np.searchsorted(shared_rank, rank[b]) - np.searchsorted(
                    shared_rank, rank[a], side="right"
                )
                xa, xb = layout.x_m[a], layout.x_m[b]
                outer = np.minimum(
                    _count_strictly_between(layout.x_m[src], xa, xb),
                    _count_strictly_between(layout.x_m[dst], xa, xb),
                )
                n = shared + outer
                ok = n <= max_skip
                parts.append((a[ok], b[ok], n[ok], EdgeKind.LANE_CHANGE))
    if not parts:
        return pd.DataFrame({"a": [], "b": [], "n_missed": [], "kind": []}, dtype=np.int64)
    frame = pd.DataFrame(
        {
            "a": np.concatenate([p[0] for p in parts]).astype(np.int64),
            "b": np.concatenate([p[1] for p in parts]).astype(np.int64),
            "n_missed": np.concatenate([p[2] for p in parts]).astype(np.int64),
            "kind": np.concatenate([np.full(p[0].size, int(p[3])) for p in parts]),
        }
    )
    frame = frame.sort_values(["a", "b", "n_missed", "kind"], kind="stable")
    return frame.drop_duplicates(["a", "b"]).reset_index(drop=True)


def _count_strictly_between(sorted_x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """How many of ``sorted_x`` lie strictly between ``lo`` and ``hi``."""
    xs = np.sort(sorted_x)
    return np.maximum(
        np.searchsorted(xs, hi, side="left") - np.searchsorted(xs, lo, side="right"), 0
    )


def _sensors_within(
    layout: Layout,
    sensor: np.ndarray,
    x: np.ndarray,
    reach_m: np.ndarray,
    ahead: bool,
) -> np.ndarray:
    """Sensors of a detection's lane sequence passed within ``reach_m`` before (or after) it.

    The fewest over the lanes the detection's line bounds; ``inf`` reach counts the whole
    sequence to the road's start (end).
    """
    best = np.full(sensor.size, np.iinfo(np.int64).max, dtype=np.int64)
    for lane in range(layout.n_lanes):
        seq = layout.lane_sensors(lane)
        pos_of = np.full(layout.n_sensors, -1, dtype=np.int64)
        pos_of[seq] = np.arange(seq.size)
        pos = pos_of[sensor]
        member = pos >= 0
        xs = layout.x_m[seq]
        if ahead:
            stop = np.searchsorted(xs, x + reach_m, side="left")
            count = np.maximum(stop - pos - 1, 0)
        else:
            start = np.searchsorted(xs, x - reach_m, side="right")
            count = np.maximum(pos - start, 0)
        best = np.where(member, np.minimum(best, count), best)
    return np.where(best == np.iinfo(np.int64).max, 0, best)


def _entry_exit_loglik(
    model: LinkModel,
    layout: Layout,
    features: pd.DataFrame,
    speed_mps: np.ndarray,
    window: tuple[float, float],
    log_null: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Best entry and exit score of each detection (nats) and their miss counts."""
    sensor = features["sensor"].to_numpy()
    x = features["x_m"].to_numpy()
    t = features["t_on"].to_numpy()
    v = np.maximum(speed_mps, model.v_min_mps)
    before = _sensors_within(layout, sensor, x, v * np.maximum(t - window[0], 0.0), ahead=False)
    after = _sensors_within(layout, sensor, x, v * np.maximum(window[1] - t, 0.0), ahead=True)
    zero = np.zeros(t.size)
    entry_edge = costs.entry_loglik(model, before, True, log_null)
    entry_break = costs.entry_loglik(model, zero, False, log_null)
    exit_edge = costs.exit_loglik(model, after, True)
    exit_break = costs.exit_loglik(model, zero, False)
    entry = np.maximum(entry_edge, entry_break)
    exit_ = np.maximum(exit_edge, exit_break)
    n_before = np.where(entry_edge >= entry_break, before, 0)
    n_after = np.where(exit_edge >= exit_break, after, 0)
    return entry, exit_, n_before, n_after


def _candidate_links(
    model: LinkModel,
    features: pd.DataFrame,
    layout: Layout,
    predictor: LinkPredictor,
    pairs: pd.DataFrame,
    exit_loglik: np.ndarray,
    entry_floor: float,
    sources: np.ndarray | None = None,
):
    """Yield (source, target, n_missed, kind, travel) chunks of detection pairs worth
    scoring, from every detection or from the ``sources`` (bool mask); ``travel`` is the
    links' :func:`travel_parts`.

    Each source detection's targets at the pair's second sensor are those whose ``t_on`` lies
    in the hard travel-time bounds and where the time term can still beat the exact pruning
    bound; found by one :func:`numpy.searchsorted` on times keyed by sensor. A target that
    may be a merged event the vehicle ended (:func:`costs.merged_shift`) is found the same
    way by its ``t_off`` less the vehicle's predicted occupancy, in the window where the
    merged reading can beat the bound; the two searches are kept disjoint by ``t_on``. The
    travel prediction (s, s²) is the source's over the pair's distance, made once per source
    and sensor pair.
    """
    sensor = features["sensor"].to_numpy().astype(np.int64)
    t_on = features["t_on"].to_numpy(dtype=float)
    t_off = features["t_off"].to_numpy(dtype=float)
    order = np.lexsort((np.arange(t_on.size), t_on, sensor))
    by_off = np.lexsort((np.arange(t_on.size), t_off, sensor))
    t0 = float(t_on.min())
    x_s = layout.x_m
    dx_all = x_s[pairs["b"].to_numpy()] - x_s[pairs["a"].to_numpy()]
    lo_hard, hi_hard = costs.travel_time_bounds(model, dx_all)
    # A key that sorts by sensor then time and leaves room for every query window.
    stride = float(t_off.max() - t0) + float(np.max(hi_hard, initial=0.0)) + 1.0
    key = sensor[order] * stride + (t_on[order] - t0)
    key_off = sensor[by_off] * stride + (t_off[by_off] - t0)
    key_on = sensor * stride + (t_on - t0)  # key's values by detection row
    occupancy = features["occupancy_s"].to_numpy(dtype=float)
    block_start = np.searchsorted(sensor[order], np.arange(layout.n_sensors), side="left")
    block_end = np.searchsorted(sensor[order], np.arange(layout.n_sensors), side="right")
    n_at = block_end - block_start
    sig_bound = _max_signature_loglik(model) - model.log_false_density
    # A source's link to its successor gains keep_nats: its search reaches that much further.
    keep = successor(predictor, np.arange(t_on.size)) if model.keep_nats else None
    keep_gain = np.zeros(t_on.size) if keep is None else model.keep_nats * (keep >= 0)

    a, b = pairs["a"].to_numpy(), pairs["b"].to_numpy()
    miss, kind = pairs["n_missed"].to_numpy(), pairs["kind"].to_numpy()
    per_pair = n_at[a]
    groups = np.cumsum(per_pair) // _QUERY_CHUNK
    for g in np.unique(groups):
        sel = np.flatnonzero((groups == g) & (per_pair > 0))
        if sel.size == 0:
            continue
        q_pair = np.repeat(sel, per_pair[sel])
        q_src = order[ragged_arange(block_start[a[sel]], per_pair[sel])]
        if sources is not None:
            q_pair, q_src = q_pair[sources[q_src]], q_src[sources[q_src]]
        dx = dx_all[q_pair]
        mean, var, other = travel_parts(predictor, q_src, dx)
        need = (
            exit_loglik[q_src] + entry_floor - sig_bound - costs.detect_loglik(model, miss[q_pair])
        ) - keep_gain[q_src]
        lo, hi = _mixture_window(model, dx, mean, var, other, need)
        lo = np.maximum(lo, lo_hard[q_pair])
        hi = np.minimum(hi, hi_hard[q_pair])
        open_ = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
        base = b[q_pair] * stride + (t_on[q_src] - t0)
        first = np.searchsorted(key, base + lo, side="left")
        last = np.searchsorted(key, base + hi, side="right")
        count = np.where(open_, last - first, 0)
        q = np.repeat(np.arange(q_src.size), count)
        tgt = order[ragged_arange(first, count)]
        if model.p_merged > 0:
            more, at, own = _merged_targets(
                model,
                predictor,
                q_src,
                mean,
                var,
                need,
                (lo_hard[q_pair], hi_hard[q_pair]),
                key_off,
                base,
            )
            at = by_off[at]
            # New ones only: t_on before the first search's window, occupancy above the own;
            # and t_on inside the hard bounds, so that a track's times never run backwards.
            before = key_on[at] < np.where(open_, base + lo, np.inf)[more]
            after = key_on[at] >= (base + lo_hard[q_pair])[more]
            fresh = (occupancy[at] > own) & before & after
            q, tgt = np.concatenate([q, more[fresh]]), np.concatenate([tgt, at[fresh]])
        pair = q_pair[q]
        other_q = None if other is None else tuple(part[q] for part in other)
        yield q_src[q], tgt, miss[pair], kind[pair], (mean[q], var[q], other_q)


def _mixture_window(model, dx, mean, var, other, need):
    """Travel times (s) where the time term of a prediction ``mean``, ``var`` (s, s²) over
    ``dx`` (m), mixed with its second part ``other`` where it has one (:func:`travel_parts`),
    can reach ``need`` (nats): (lo, hi), NaN where it cannot."""
    mixed = np.zeros(0, dtype=np.int64) if other is None else np.flatnonzero(np.isfinite(other[2]))
    if mixed.size == 0:
        return _travel_window(model, dx, mean, var, need)
    # A mixture (1 − w)·a + w·b reaches e^need only if one of its parts reaches half of it:
    # the union of each part's window at that share.
    log_w = other[2][mixed]
    main_need = np.array(need, dtype=float)
    with np.errstate(divide="ignore"):
        main_need[mixed] -= np.log(2.0) + np.log1p(-np.exp(log_w))
    lo, hi = _travel_window(model, dx, mean, var, main_need)
    o_need = need[mixed] - np.log(2.0) - log_w
    o_lo, o_hi = _travel_window(model, dx[mixed], other[0][mixed], other[1][mixed], o_need)
    lo[mixed], hi[mixed] = np.fmin(lo[mixed], o_lo), np.fmax(hi[mixed], o_hi)
    return lo, hi


def _travel_window(model, dx, mean, var, need):
    """Travel times (s) where the time term of a prediction ``mean``, ``var`` (s, s²) over
    ``dx`` (m) can reach ``need`` (nats): its Gaussian's window and its broad component's."""
    half = costs.time_window(model, var, need)
    broad_lo, broad_hi = costs.broad_travel_window_above(model, dx, mean, need)
    with np.errstate(invalid="ignore"):
        return np.fmin(mean - half, broad_lo), np.fmax(mean + half, broad_hi)


def _merged_targets(model, predictor, q_src, mean, var, need, hard, key_off, base):
    """The targets of queries ``q_src`` (travel ``mean``, ``var``, s and s²) that may be
    merged events the vehicle ended (:func:`costs.merged_shift`; sources at
    ``merged_min_speed_mps`` or faster): ``t_off`` less the source's predicted occupancy
    within the window where a merged reading of :func:`costs.link_loglik` can still reach
    ``need`` (nats) and the ``hard`` travel-time bounds. Returns the query of each, its
    position in ``key_off`` (keys by sensor and ``t_off``, offset like ``base``) and the
    predicted occupancy (s)."""
    log_occ, occ_var = predictor.signature(q_src, q_src, np.ones(q_src.size, dtype=bool))[:2]
    # The better of the two readings' weights: p_merged, or a satellite's density (at most
    # the null's) over the occupancy's (costs.merged_occupancy_log_density).
    weight = np.maximum(
        np.log(model.p_merged),
        model.log_false_density - costs.merged_occupancy_log_density(model, log_occ),
    )
    half = costs.time_window(model, var, need - weight)
    steady = np.isfinite(occ_var) & (predictor.speed_mps[q_src] >= model.merged_min_speed_mps)
    with np.errstate(invalid="ignore", over="ignore"):
        own = np.where(steady, np.exp(log_occ), np.nan)
        lo = np.maximum(mean - half, hard[0]) + own
        hi = np.minimum(mean + half, hard[1]) + own
        ok = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
    first = np.searchsorted(key_off, np.where(ok, base + lo, 0.0), side="left")
    last = np.searchsorted(key_off, np.where(ok, base + hi, 0.0), side="right")
    count = np.where(ok, last - first, 0)
    query = np.repeat(np.arange(q_src.size), count)
    return query, ragged_arange(first, count), own[query]


def detection_null_density(
    model: LinkModel,
    features: pd.DataFrame,
    layout: Layout,
    predictor: LinkPredictor,
    candidates: pd.DataFrame | None = None,
) -> np.ndarray:
    """Each detection's log density (1/s) as no link's target: false, or the split part or
    far-line reading of another detection's vehicle (:func:`costs.null_log_density`).

    ``candidates`` are :func:`flowtrack.satellites.candidates` of the same ``features`` and
    ``predictor`` if computed already."""
    if candidates is None:
        candidates = satellites.candidates(model, features, layout, predictor)
    return costs.null_log_density(
        model, len(features), candidates["satellite"].to_numpy(), candidates["score"].to_numpy()
    )


@dataclass(frozen=True)
class ScoredLinks:
    """Every candidate link one build scored, before pruning, so that a later build over the
    same detections takes over the links of sources whose predictions did not change
    (:func:`build_graph_links` ``reuse``).

    ``score`` is the link's log-likelihood ratio before the target's null density is taken
    off (nats; :func:`costs.link_loglik` ``total`` with a null density of 0), ``fused`` its
    fused reading (:func:`costs.link_loglik`, before the target's satellite density); the
    others are as in :class:`FlowGraph`.
    """

    source: np.ndarray
    target: np.ndarray
    n_missed: np.ndarray
    kind: np.ndarray
    score: np.ndarray
    target_lane: np.ndarray
    fused: np.ndarray

    def total(self, model: LinkModel, log_null: np.ndarray) -> np.ndarray:
        """Each link's log-likelihood ratio against its target's ``log_null`` density
        (nats): the score and the fused reading (:func:`costs.link_loglik`) mixed, the null
        taken off."""
        return costs.with_fused(model, self.score, self.fused, log_null[self.target])

    def __getitem__(self, rows) -> ScoredLinks:
        """The links at ``rows`` (a mask or indices)."""
        return ScoredLinks(*(a[rows] for a in self._arrays()))

    def _arrays(self):
        return (
            self.source,
            self.target,
            self.n_missed,
            self.kind,
            self.score,
            self.target_lane,
            self.fused,
        )

    @staticmethod
    def concat(parts: list[ScoredLinks]) -> ScoredLinks:
        """The links of every part, in order."""
        if not parts:
            empty = np.zeros(0, dtype=np.int32)
            return ScoredLinks(
                empty,
                empty,
                empty.astype(np.int8),
                empty.astype(np.int8),
                np.zeros(0),
                empty.astype(np.int8),
                np.zeros(0),
            )
        return ScoredLinks(
            *(np.concatenate(c) for c in zip(*(p._arrays() for p in parts), strict=True))
        )


def build_graph(
    detections: pd.DataFrame,
    layout: Layout,
    model: LinkModel | None = None,
    *,
    max_skip: int = 3,
    window: tuple[float, float] | None = None,
    predictor: LinkPredictor | None = None,
    features: pd.DataFrame | None = None,
    carried: np.ndarray | None = None,
    log_null: np.ndarray | None = None,
) -> FlowGraph:
    """Build the time-space graph of a set of detections.

    Parameters
    ----------
    detections : DataFrame
        The contract's detections (:func:`flowtrack.io.read_detections`); detection ``i`` is
        row ``i``.
    layout : Layout
        The sensor geometry; every ``sensor_id`` must be in it.
    model : LinkModel, optional
        The link likelihood's parameters (``LinkModel()`` if omitted).
    max_skip : int
        Most sensors of a lane's sequence a link may skip (missed detections), 0–8. Default 3
        (with co-located lines one missed cross-section is two sensors).
    window : (float, float), optional
        Time window ``(start, end)``, s: tracks may start at ``start`` and end at ``end``
        anywhere on the road at the cost of the sensors they would have passed inside it.
        Default: the first and last ``t_on``.
    predictor : LinkPredictor, optional
        Source of the link predictions; :class:`DetectionPrior` if omitted.
    features : DataFrame, optional
        :func:`features.detection_features` of ``detections`` if already computed (with
        ``model.effective_length_m``).
    carried : array of int, optional
        Detections that start a track carried in from earlier decisions (the last detection
        a previous window committed to it, :mod:`flowtrack.windows`). Such a track must go
        on or exit: no link enters a carried detection, and its ``ENTRY`` edge, which stands
        for the flow already carried into it, costs ``−(exit cost + 1 nat)`` so that every
        optimum takes it — the optima of a supply of one unit at the detection, kept as a
        circulation. The objective then includes ``Σ −(exit cost + 1)`` over them.
    log_null : array, optional
        Each detection's :func:`detection_null_density` (1/s) if computed already, e.g. over
        a wider set of detections than the graph's (a window's neighbours in time).

    Returns
    -------
    FlowGraph
    """
    return build_graph_links(
        detections,
        layout,
        model,
        max_skip=max_skip,
        window=window,
        predictor=predictor,
        features=features,
        carried=carried,
        log_null=log_null,
    )[0]


def build_graph_links(
    detections: pd.DataFrame,
    layout: Layout,
    model: LinkModel | None = None,
    *,
    max_skip: int = 3,
    window: tuple[float, float] | None = None,
    predictor: LinkPredictor | None = None,
    features: pd.DataFrame | None = None,
    carried: np.ndarray | None = None,
    log_null: np.ndarray | None = None,
    reuse: tuple[ScoredLinks, np.ndarray] | None = None,
    split: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[FlowGraph, ScoredLinks]:
    """:func:`build_graph`, and the candidate links it scored.

    ``reuse`` is an earlier build's links over the same detections and a mask of the
    sources whose predictions (travel, lane, signature, speed) are the same under this
    ``predictor``: their links are taken over instead of searched and scored again, which
    gives the same graph. The entries, exits, null densities and pruning are this build's.
    ``split`` is :func:`flowtrack.satellites.split_occupancy` of ``features`` if computed
    already (it depends on them alone, so the passes over one set of detections share it).
    """
    model = model or LinkModel()
    if not 0 <= int(max_skip) <= MAX_SKIP_LIMIT:
        raise ValueError(f"max_skip must be in 0..{MAX_SKIP_LIMIT}, got {max_skip}")
    if features is None:
        features = detection_features(detections, layout, model.effective_length_m)
    features = features.reset_index(drop=True)
    n = len(features)
    t_on = features["t_on"].to_numpy(dtype=float)
    if window is None:
        window = (float(t_on.min()), float(t_on.max())) if n else (0.0, 0.0)
    window = (float(window[0]), float(window[1]))
    if n == 0:
        empty = np.zeros(0)
        return _assemble(n, (empty,) * 6, (empty,) * 4, window, max_skip), ScoredLinks.concat([])
    predictor = predictor or DetectionPrior(features, layout, model)
    if log_null is None:
        log_null = detection_null_density(model, features, layout, predictor)
    ends = _entry_exit_loglik(model, layout, features, predictor.speed_mps, window, log_null)
    is_carried = np.zeros(n, dtype=bool)
    if carried is not None:
        is_carried[np.asarray(carried, dtype=np.int64)] = True
        ends[0][is_carried] = 1.0 - ends[1][is_carried]
        ends[2][is_carried] = 0
    entry, exit_ = ends[0], ends[1]
    entry_floor = float(costs.entry_loglik(model, np.zeros(1), False)[0])
    pairs = sensor_pairs(layout, int(max_skip))
    parts, fresh = [], None
    if reuse is not None:
        old, same = reuse
        parts.append(old[same[old.source]])
        fresh = ~same
    no_null = np.zeros(n)
    split = satellites.split_occupancy(model, features) if split is None else split
    for *chunk, (mean, var, other) in _candidate_links(
        model, features, layout, predictor, pairs, exit_, entry_floor, fresh
    ):
        for part in range(0, chunk[0].size, _CHUNK):
            cut = slice(part, part + _CHUNK)
            src, tgt, miss, kind = (c[cut] for c in chunk)
            travel = (mean[cut], var[cut], None if other is None else tuple(o[cut] for o in other))
            scores = link_scores(model, features, predictor, src, tgt, miss, no_null, travel, split)
            parts.append(
                ScoredLinks(
                    src.astype(np.int32),
                    tgt.astype(np.int32),
                    miss.astype(np.int8),
                    kind.astype(np.int8),
                    scores["total"].to_numpy(),
                    scores["target_lane"].to_numpy().astype(np.int8),
                    scores["fused"].to_numpy(),
                )
            )
    scored = ScoredLinks.concat(parts)
    src, tgt = scored.source, scored.target
    total = scored.total(model, log_null)
    keep = successor(predictor, src) if model.keep_nats else None
    if keep is not None:
        total = total + model.keep_nats * (keep == tgt)
    # Exact pruning: a link no better than an exit and an entry is never optimal.
    good = np.isfinite(total) & (total > exit_[src] + entry[tgt]) & ~is_carried[tgt]
    kept = scored[good]
    links = (kept.source, kept.target, kept.n_missed, kept.kind, -total[good], kept.target_lane)
    return _assemble(n, links, ends, window, max_skip), scored


def _assemble(n, links, ends, window, max_skip) -> FlowGraph:
    """Lay the edges out in the documented order and compute integer costs.

    ``links`` is (source, target, n_missed, kind, cost, target_lane) of the kept links,
    ``ends`` (entry score, exit score, misses before, misses after) per detection.
    """
    det = np.arange(n, dtype=np.int32)
    src, tgt, miss, kind, link_cost, lane = links
    entry, exit_, n_before, n_after = ends
    # By source, then target: one integer key sorts twice as fast as a lexsort of two.
    order = np.argsort(np.asarray(src, dtype=np.int64) * max(n, 1) + tgt, kind="stable")
    src, tgt = src[order].astype(np.int32), tgt[order].astype(np.int32)
    i32 = np.int32
    tail = np.concatenate([2 + 2 * det, np.full(n, SOURCE, i32), 3 + 2 * det, 3 + 2 * src, [SINK]])
    head = np.concatenate([3 + 2 * det, 2 + 2 * det, np.full(n, SINK, i32), 2 + 2 * tgt, [SOURCE]])
    tail, head = tail.astype(i32, copy=False), head.astype(i32, copy=False)
    capacity = np.ones(tail.size, dtype=i32)
    capacity[-1] = n
    cost = np.concatenate([np.zeros(n), -entry, -exit_, link_cost[order], [0.0]])
    kinds = np.concatenate(
        [
            np.full(n, EdgeKind.DETECTION, np.int8),
            np.full(n, EdgeKind.ENTRY, np.int8),
            np.full(n, EdgeKind.EXIT, np.int8),
            kind[order].astype(np.int8),
            [EdgeKind.RETURN],
        ]
    ).astype(np.int8, copy=False)
    n_missed = np.concatenate([np.zeros(n), n_before, n_after, miss[order], [0]]).astype(np.int8)
    target_lane = np.concatenate([np.full(3 * n, -1), lane[order], [-1]]).astype(np.int8)
    cost_int = integer_costs(cost, tail, head)
    return FlowGraph(
        n_detections=n,
        tail=tail,
        head=head,
        capacity=capacity,
        cost=cost,
        cost_int=cost_int,
        kind=kinds,
        n_missed=n_missed,
        target_lane=target_lane,
        window=window,
        max_skip=int(max_skip),
    )


def track_labels(graph: FlowGraph, flow: np.ndarray) -> np.ndarray:
    """Track of each detection from an integral circulation, −1 where it is in no track.

    Tracks are numbered 0, 1, … in the order of their first detection (edge order, i.e.
    detection index, among the entry edges), so equal flows give equal labels.

    Parameters
    ----------
    graph : FlowGraph
    flow : int array (n_edges,)
        A feasible integral circulation on ``graph``.

    Returns
    -------
    int32 array (n_detections,)
    """
    n = graph.n_detections
    flow = np.asarray(flow)
    labels = np.full(n, -1, dtype=np.int32)
    if n == 0:
        return labels
    starts = np.flatnonzero(flow[n : 2 * n] > 0)
    used = graph.links()
    used = used[flow[used] > 0]
    prev = np.arange(n, dtype=np.int64)
    prev[graph.node_detection(graph.head[used])] = graph.node_detection(graph.tail[used])
    # Pointer doubling: every detection reaches its track's first detection in log steps.
    root = prev.copy()
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    track_of_start = np.full(n, -1, dtype=np.int32)
    track_of_start[starts] = np.arange(starts.size, dtype=np.int32)
    in_track = flow[:n] > 0
    labels[in_track] = track_of_start[root[in_track]]
    return labels


def track_scores(graph: FlowGraph, flow: np.ndarray, labels: np.ndarray) -> pd.Series:
    """Log-likelihood ratio of each track in a solution, nats (``−`` the cost of its entry,
    links and exit), indexed by track label."""
    flow = np.asarray(flow)
    used = np.flatnonzero(
        (flow > 0) & (graph.kind != EdgeKind.DETECTION) & (graph.kind != EdgeKind.RETURN)
    )
    exit_ = graph.kind[used] == EdgeKind.EXIT
    det = np.where(
        exit_, graph.node_detection(graph.tail[used]), graph.node_detection(graph.head[used])
    )
    track = np.asarray(labels)[det]
    return pd.Series(-graph.cost[used]).groupby(track).sum()
