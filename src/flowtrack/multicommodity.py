r"""The paper's multi-commodity formulation as a linear program, for difficult congested slices.

:class:`MultiCommodityTracker` states tracking as the paper does: every vehicle is a
*commodity* of demand 1, the detections are nodes of capacity 1 shared by all commodities,
and an edge's cost depends on the commodity that uses it. It solves the LP relaxation
(cvxpy with HiGHS or Clarabel), reports its bound, rounds the solution to a feasible integral
one and reports the gap.

Formulation
-----------
A first single-commodity solve (:class:`flowtrack.flow.FlowTracker`, its passes and sensor
calibration: clock offsets and strength gains) gives the tracks; its corrected features are
used throughout.

- **Tracked commodities** ``k = 1 … K``: one per first-pass track with at least
  ``min_detections`` chain detections. Each has its own source ``s_k`` and sink ``t_k`` with
  supply 1 and its own split copy ``in_i^k → out_i^k`` of every detection of its *corridor*:
  the detections, at the sensors bounding the track's lane, whose ``t_on`` lies within
  ``corridor_s`` seconds of the track's passing time there (interpolated between its own
  detections; beyond its first and last detection, ``extend_m`` metres extrapolated at its
  end speed, floored at 2 m/s, the window widened by half the extrapolated time). Its edges,
  as in the single-commodity graph: entries ``s_k → in_i^k`` and exits ``out_i^k → t_k`` at
  the generic entry and exit costs, links and skip links ``out_i^k → in_j^k`` over missed
  sensors (the candidate pairs of the generic graph and of the flow's last pass, both ends
  in the corridor), and a *bypass* ``s_k → t_k`` of cost 0: the vehicle is not there, its
  detections are explained otherwise. A link is priced from the commodity's **own** Kalman
  state at the link's source: its causal filtered state at its last own detection before the
  source (:func:`flowtrack.tracks.track_states`), predicted to the source's time and updated
  with it as a position measurement; lane and signature (occupancy, per-line strength) as
  :class:`flowtrack.predictors.TrackPredictor` gives them at that own detection; scored by
  the shared :func:`flowtrack.graph.link_scores` — and the commodity takes the better of that
  score and the link's generic score: otherwise a vehicle would gain by breaking into a new
  one just to be priced generically where its own prediction is off (after a stop, when it
  accelerates), and the LP fragments tracks (measured before the clock change of the
  flow tracker: IDF1 0.842 against 0.869 with the better-of rule on the benchmark slice).
  A link no better for the commodity than exiting at its source and entering at its target
  (generic costs) is pruned — by the commodity's own likelihood; not exact here (the rest
  of the path would be priced differently), unlike in the single-commodity graph.
- **The new-vehicle commodity** ``k = 0``: the whole single-commodity graph
  (:func:`flowtrack.graph.build_graph`, bare-detection costs, return arc of capacity ``n``):
  any number of vehicles not among the tracked ones. One generic commodity rather than one
  per lane or speed class: the generic costs read the lane from each detection's line and
  side and the speed from the local traffic speed, so per-class copies would repeat the
  graph with near-equal costs and double the LP.
- **Missing detections** are skip edges, as in the single-commodity graph
  (:mod:`flowtrack.graph`): with commodity-dependent costs and separate identities per
  commodity the paper's shared missed-detection node would add nothing but rows.
- **Constraints**: conservation at every node of every commodity; for each detection ``i``,
  ``Σ_k f(in_i^k → out_i^k) ≤ 1``; ``0 ≤ f ≤ capacity``. Objective: the total cost
  (nats, ``−`` the log-likelihood ratio of all tracks against all detections being false),
  minimised.

Rounding. Shared capacities break total unimodularity, so a vertex may be fractional.
:attr:`MultiCommodityTracker.fractional_` counts the fractional edge flows. The repair, which
always gives a feasible integral point: each tracked commodity follows its heaviest path
(the out-edge of largest flow at every node); paths are accepted in order of their
bottleneck flow, a path whose detection is already taken is cut before it (exiting at its
last free detection) and dropped if that prefix does not pay (cost ≥ 0, the bypass); the
new-vehicle commodity is then solved exactly (integer min-cost circulation,
:func:`flowtrack.solvers.solve_flow`) on the detections left. The rounded objective is
never below the LP bound; ``gap_`` is their difference relative to ``|lp_bound_|``. On an
integral LP optimum the repair returns a solution of the same cost.

Notes
-----
Size limits, measured on this 2-core machine (shared, load 2–6) with HiGHS on ``stopgo``
slices of the paper's road (``benchmarks/bench_lp.py --scaling``): about 25–30 variables and
7 conservation rows per detection; 8,000 detections → 0.20 M variables, 3.9–10 s in HiGHS,
0.8 GiB peak; 16,800 → 0.45 M, 11–26 s, 1.4 GiB; 28,000 → 0.84 M, 24–53 s, 2.5 GiB;
39,600 → 1.18 M, 39–79 s, 3.3 GiB (five runs; the machine's load moves the times up to 2×):
0.5–2 ms of HiGHS per detection, about 85–100 KiB of memory per detection. Clarabel takes
10–14× HiGHS (146–244 s at 16,800). The LP assembly (corridors, commodity costs) takes
0.5–4 s, the first single-commodity solve 0.7–7 s.

:data:`MAX_DETECTIONS` (40,000) is enforced: the method solves its whole input as one
window — no sliding windows, since the carried-track machinery of :mod:`flowtrack.windows`
drives :func:`flowtrack.flow.solve_passes`, not this LP — and refuses larger inputs with
:class:`InputTooLarge`; cut a slice (a few minutes of a road) or use the ``flow`` method.

cvxpy's own work (building and canonicalising the problem, ``timings_["compile"]``) is
about 10–15 % of HiGHS's time (2.3–3.1 s against 20–24 s at 16,800 detections, 10.6 s
against 79 s at 39,600); passing the same LP to highspy directly takes 0.5 s at 16,800 but
leaves the simplex as it is, so the solvers are called through cvxpy, which also gives
Clarabel through the same code.

Edge costs of a commodity are fixed per edge: a link's price uses the commodity's state
from its own first-pass detections and the link's source, not the other detections the
LP's path may have taken in between. The corridor and the costs come from the first pass,
so the LP refines its tracks; it cannot find a vehicle the first pass did not place near
the right detections (the new-vehicle commodity can, with generic costs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.sparse as sp

from flowtrack import costs, kalman, satellites
from flowtrack._arrays import ragged_arange
from flowtrack.costs import LinkModel
from flowtrack.flow import FlowTracker, absorb_satellites
from flowtrack.graph import (
    DetectionPrior,
    EdgeKind,
    FlowGraph,
    build_graph,
    detection_null_density,
    link_scores,
    track_labels,
    track_scores,
)
from flowtrack.layout import Layout, line_bounds_lane
from flowtrack.predictors import STEADY_SPEED_MPS, TrackPredictor
from flowtrack.solvers import INTEGRALITY_TOL, Network, SolverError, solve_flow
from flowtrack.tracks import DETECTION_LEAD_M, SMOOTHING_Q, build_result, track_lanes, track_states

LP_SOLVERS = {"highs": "HIGHS", "clarabel": "CLARABEL"}
"""Backends of the LP: this package's name → cvxpy's."""

MAX_DETECTIONS = 40_000
"""Largest input solved (see the module Notes): about 1.2 M variables, 80 s of HiGHS, 3.4 GiB."""

EXTRAPOLATION_SPEED_MPS = 2.0
"""Floor of the end speed at which a corridor is extrapolated beyond a track's ends, m/s."""


class InputTooLarge(ValueError):
    """More detections than the LP is allowed to take (``max_detections``)."""


_CHUNK = 1 << 18
"""Commodity links scored at once (bounds the working memory)."""


@dataclass(frozen=True)
class MultiCommodityLP:
    """The assembled LP: ``min cost·f`` s.t. ``conservation f = supply``, ``capacity f ≤ 1``,
    ``0 ≤ f ≤ upper``.

    Attributes
    ----------
    cost : float array (n_vars,)
        Nats per unit of flow.
    upper : float array (n_vars,)
    conservation : csr_matrix (n_nodes, n_vars)
        Node–edge incidence (``+1`` at the head, ``−1`` at the tail) of every commodity's
        nodes; commodity 0 (new vehicles) uses the generic graph's node ids.
    supply : float array (n_nodes,)
        ``−1`` at a tracked commodity's source, ``+1`` at its sink, 0 elsewhere.
    capacity : csr_matrix (n_detections, n_vars)
        Each detection's edges, one per commodity that has it.
    commodity : int32 array (n_vars,)
        0 for the new-vehicle commodity, ``1 … K`` for tracked ones.
    kind : int8 array (n_vars,)
        :class:`flowtrack.graph.EdgeKind`; ``RETURN`` is commodity 0's return arc or a
        tracked commodity's bypass.
    tail_det, head_det : int32 arrays (n_vars,)
        Detection at the edge's tail / head (−1 at a source or sink).
    tail, head : int32 arrays (n_vars,)
        Global node ids (rows of ``conservation``).
    n_generic : int
        The first ``n_generic`` variables are the generic graph's edges, in its order.
    """

    cost: np.ndarray
    upper: np.ndarray
    conservation: sp.csr_matrix
    supply: np.ndarray
    capacity: sp.csr_matrix
    commodity: np.ndarray
    kind: np.ndarray
    tail_det: np.ndarray
    head_det: np.ndarray
    tail: np.ndarray
    head: np.ndarray
    n_generic: int

    @property
    def n_vars(self) -> int:
        """Number of variables (edges over all commodities)."""
        return int(self.cost.size)

    def objective(self, flow: np.ndarray) -> float:
        """``cost · flow``, nats."""
        return float(np.dot(self.cost, flow))


# --------------------------------------------------------------------------- commodities


def corridors(
    features: pd.DataFrame,
    layout: Layout,
    chain: np.ndarray,
    labels: np.ndarray,
    corridor_s: float,
    extend_m: float,
) -> pd.DataFrame:
    """The detections each tracked commodity may use (see the module docstring).

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    layout : Layout
    chain : int array (n_detections,)
        First-pass chain label of each detection (−1 none).
    labels : int array (K,)
        The chain labels that are commodities; commodity ``k + 1`` is ``labels[k]``.
    corridor_s : float
        Half width of the corridor around the track's passing times, s.
    extend_m : float
        How far beyond its first and last detection a corridor reaches, m.

    Returns
    -------
    DataFrame
        ``commodity`` (1 … K) and ``det``, one row per pair, sorted by them; every own chain
        detection is in its commodity's corridor.
    """
    t = features["t_on"].to_numpy(dtype=float)
    x = features["x_m"].to_numpy(dtype=float)
    sensor = features["sensor"].to_numpy().astype(np.int64)
    lane = track_lanes(features, chain, layout.n_lanes)
    speed = track_states(features, chain, features["occupancy_speed_mps"].to_numpy())[0][:, 1]
    own = np.flatnonzero(np.isin(chain, labels))
    own = own[np.lexsort((t[own], chain[own]))]
    bounds = (
        np.searchsorted(chain[own], labels, side="left"),
        np.searchsorted(chain[own], labels, side="right"),
    )
    xs_all, line_all = layout.x_m, layout.line
    q_k, q_s, q_t, q_half = [], [], [], []
    for k, (begin, end) in enumerate(zip(*bounds, strict=True)):
        rows = own[begin:end]
        # Passing time and lane at each sensor position, from the track's own detections.
        per_x = pd.DataFrame({"x": x[rows], "t": t[rows]}).groupby("x")["t"].mean()
        px, pt = per_x.index.to_numpy(), per_x.to_numpy()
        first, last = rows[0], rows[-1]
        near = np.clip(np.searchsorted(x[rows], xs_all), 0, rows.size - 1)
        keep = (xs_all >= px[0] - extend_m) & (xs_all <= px[-1] + extend_m)
        sensor_lane = lane[rows][near]
        keep &= line_bounds_lane(line_all, sensor_lane)
        s = np.flatnonzero(keep)
        xs = xs_all[s]
        tp = np.interp(xs, px, pt)
        v_first = max(speed[first], EXTRAPOLATION_SPEED_MPS)
        v_last = max(speed[last], EXTRAPOLATION_SPEED_MPS)
        tp = np.where(xs < px[0], pt[0] - (px[0] - xs) / v_first, tp)
        tp = np.where(xs > px[-1], pt[-1] + (xs - px[-1]) / v_last, tp)
        extra = np.where(xs < px[0], pt[0] - tp, np.where(xs > px[-1], tp - pt[-1], 0.0))
        q_k.append(np.full(s.size, k + 1))
        q_s.append(s)
        q_t.append(tp)
        q_half.append(corridor_s + 0.5 * extra)
    if not q_k:
        return pd.DataFrame({"commodity": np.zeros(0, np.int64), "det": np.zeros(0, np.int64)})
    q_k, q_s, q_t, q_half = (np.concatenate(a) for a in (q_k, q_s, q_t, q_half))
    # One search on times keyed by sensor, the windows clipped to the data's time span.
    order = np.lexsort((t, sensor))
    t0, t1 = float(t.min()), float(t.max())
    stride = t1 - t0 + 1.0
    key = sensor[order] * stride + (t[order] - t0)
    lo = np.maximum(q_t - q_half, t0) - t0 + q_s * stride
    hi = np.minimum(q_t + q_half, t1) - t0 + q_s * stride
    first = np.searchsorted(key, lo, side="left")
    count = np.where(hi >= lo, np.searchsorted(key, hi, side="right") - first, 0)
    # Labels are sorted (np.flatnonzero), so searchsorted maps each own row to its commodity.
    pairs = pd.DataFrame(
        {
            "commodity": np.concatenate(
                [np.repeat(q_k, count), np.searchsorted(labels, chain[own]) + 1]
            ),
            "det": np.concatenate([order[ragged_arange(first, count)], own]),
        }
    )
    pairs = pairs.drop_duplicates().sort_values(["commodity", "det"], kind="stable")
    return pairs.reset_index(drop=True)


class CommodityPredictor:
    """Link predictions for tracked commodities at sources in their corridors.

    Implements :class:`flowtrack.graph.LinkPredictor` over an extended detection table: rows
    ``0 … n−1`` are the detections, row ``n + v`` the ``v``-th (commodity, detection) pair of
    ``pairs`` as a link source. Its state is the commodity's causal Kalman state at its last
    own chain detection up to that detection, predicted to the detection's time and updated
    with it (the state itself where the detection is its own); lane and signature as the
    :class:`flowtrack.predictors.TrackPredictor` of the first pass at that own detection.
    A pair before the commodity's first detection predicts from the detection alone.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    layout : Layout
    model : LinkModel
    chain : int array (n_detections,)
        First-pass chain labels.
    labels : int array (K,)
        Chain label of each commodity ``1 … K``.
    pairs : DataFrame
        :func:`corridors`.
    q : float
        White-acceleration intensity of the CV filter, m²/s³.
    """

    def __init__(self, features, layout, model, chain, labels, pairs, q=SMOOTHING_Q):
        n = len(features)
        self.n, self.q, self.model = n, q, model
        self.prior = DetectionPrior(features, layout, model)
        self.track = TrackPredictor(features, layout, model, chain, q, self.prior.speed_mps)
        t = features["t_on"].to_numpy(dtype=float)
        det = pairs["det"].to_numpy()
        label = labels[pairs["commodity"].to_numpy() - 1]
        own = np.flatnonzero(np.isin(chain, labels))
        own = own[np.lexsort((t[own], chain[own]))]
        # Last own detection at or before each pair's time, by one search on (label, t).
        t0 = float(t.min(initial=0.0))
        stride = float(np.ptp(t)) + 1.0 if n else 1.0
        own_key = np.searchsorted(labels, chain[own]) * stride + (t[own] - t0)
        pair_key = (pairs["commodity"].to_numpy() - 1) * stride + (t[det] - t0)
        pos = np.searchsorted(own_key, pair_key, side="right") - 1
        same = (pos >= 0) & (chain[own[np.maximum(pos, 0)]] == label)
        last = np.where(same, own[np.maximum(pos, 0)], -1)
        last = np.where(chain[det] == label, det, last)
        x, P = track_states(features, chain, self.prior.speed_mps, q, smooth=False)
        known = last >= 0
        xv, Pv = np.zeros((det.size, 2)), np.zeros((det.size, 2, 2))
        xv[known], Pv[known] = x[last[known]], P[last[known]]
        moved = np.flatnonzero(known & (last != det))
        if moved.size:
            F, Q = kalman.cv_model(t[det[moved]] - t[last[moved]], q)
            xp, Pp = kalman.predict(xv[moved], Pv[moved], F, Q)
            z = features["x_m"].to_numpy()[det[moved]] - DETECTION_LEAD_M
            r = kalman.measurement_variance(np.maximum(xp[:, 1], model.v_min_mps))
            xv[moved], Pv[moved], _, _ = kalman.update(xp, Pp, z, r)
        self.det, self.last, self.x, self.P = det, last, xv, Pv
        speed = self.prior.speed_mps[det].copy()
        speed[known] = np.maximum(xv[known, 1], model.v_min_mps)
        self.speed_mps = np.concatenate([self.prior.speed_mps, speed])

    def rows(self, features: pd.DataFrame) -> pd.DataFrame:
        """The extended detection table: the detections, then one row per pair's detection."""
        return pd.concat([features, features.iloc[self.det]], ignore_index=True)

    def travel(self, source, dx_m):
        """Travel time (s) over ``dx_m`` from the pair's state, and its variance (s²)."""
        v = np.asarray(source) - self.n
        dx_m = np.asarray(dx_m, dtype=float)
        mean, var = self.prior.travel(self.det[v], dx_m)
        steady = (self.last[v] >= 0) & (self.speed_mps[self.n + v] >= STEADY_SPEED_MPS)
        if steady.any():
            s = v[steady]
            target = self.x[s, 0] + dx_m[steady]
            tau, tau_var = kalman.predict_arrival(
                self.x[s], self.P[s], target, self.q, v_min=self.model.v_min_mps
            )
            mean, var = mean.copy(), var.copy()
            mean[steady], var[steady] = tau, tau_var
        return mean, var

    def lane_prob(self, source):
        """The commodity's lane at its last own detection, (n, n_lanes)."""
        v = np.asarray(source) - self.n
        known = self.last[v] >= 0
        return np.where(
            known[:, None],
            self.track.lane_prob(np.where(known, self.last[v], 0)),
            self.prior.lane_prob(self.det[v]),
        )

    def signature(self, source, target, same_line):
        """The commodity's occupancy and per-line strength at its last own detection."""
        v = np.asarray(source) - self.n
        known = self.last[v] >= 0
        tracked = self.track.signature(np.where(known, self.last[v], 0), target, same_line)
        bare = self.prior.signature(self.det[v], target, same_line)
        return tuple(np.where(known, a, b) for a, b in zip(tracked, bare, strict=True))


def commodity_links(
    model: LinkModel,
    features: pd.DataFrame,
    predictor: CommodityPredictor,
    pairs: pd.DataFrame,
    candidates: pd.DataFrame,
    generic: FlowGraph,
    log_null: np.ndarray,
) -> pd.DataFrame:
    """Links of the tracked commodities, priced by each one's own state.

    ``candidates`` are detection pairs ``a → b`` (``a``, ``b``, ``n_missed``, ``kind``); a
    commodity gets those with both ends in its corridor whose score beats exiting at ``a``
    and entering at ``b`` (the generic graph's costs). A link's score is the better of the
    commodity's own (``predictor``) and the generic graph's where it has the link. Returns
    ``pair_a``, ``pair_b`` (rows of ``pairs``), ``kind`` and ``cost`` (nats).
    """
    n = len(features)
    key = pairs["commodity"].to_numpy() * n + pairs["det"].to_numpy()
    by_det = pairs.sort_values(["det", "commodity"], kind="stable")
    det_sorted = by_det["det"].to_numpy()
    a = candidates["a"].to_numpy()
    lo, hi = np.searchsorted(det_sorted, a, "left"), np.searchsorted(det_sorted, a, "right")
    link = np.repeat(np.arange(a.size), hi - lo)
    pa = by_det.index.to_numpy()[ragged_arange(lo, hi - lo)]
    commodity = pairs["commodity"].to_numpy()[pa]
    kb = commodity * n + candidates["b"].to_numpy()[link]
    pb = np.searchsorted(key, kb)
    inside = (pb < key.size) & (key[np.minimum(pb, key.size - 1)] == kb)
    link, pa, pb = link[inside], pa[inside], pb[inside]
    rows = predictor.rows(features)
    # The pairs' rows copy detections: the split readings are the detections' own.
    joined, log_weight = satellites.split_occupancy(model, features)
    pad = len(rows) - n
    split = (np.r_[joined, np.full(pad, np.nan)], np.r_[log_weight, np.full(pad, -np.inf)])
    entry, exit_ = -generic.cost[n : 2 * n], -generic.cost[2 * n : 3 * n]
    g_links = generic.links()
    g_key = generic.node_detection(generic.tail[g_links]).astype(np.int64) * n
    g_key = g_key + generic.node_detection(generic.head[g_links])
    g_order = np.argsort(g_key, kind="stable")
    g_key, g_score = g_key[g_order], -generic.cost[g_links][g_order]
    kept = []
    for part in range(0, link.size, _CHUNK):
        sel = slice(part, part + _CHUNK)
        src, tgt = pairs["det"].to_numpy()[pa[sel]], candidates["b"].to_numpy()[link[sel]]
        scores = link_scores(
            model,
            rows,
            predictor,
            n + pa[sel],
            tgt,
            candidates["n_missed"].to_numpy()[link[sel]],
            np.zeros(log_null.size),
            split=split,
        )
        total = costs.with_fused(model, scores["total"], scores["fused"], log_null[tgt])
        # The better of the commodity's own prediction and the bare-detection one: breaking
        # a vehicle into a new one must never pay just to be priced generically.
        query = src.astype(np.int64) * n + tgt
        pos = np.minimum(np.searchsorted(g_key, query), max(g_key.size - 1, 0))
        hit = (g_key.size > 0) & (g_key[pos] == query)
        total = np.where(hit, np.fmax(total, g_score[pos]), total)
        good = np.isfinite(total) & (total > exit_[src] + entry[tgt])
        kept.append(
            pd.DataFrame(
                {
                    "pair_a": pa[sel][good],
                    "pair_b": pb[sel][good],
                    "kind": candidates["kind"].to_numpy()[link[sel]][good],
                    "cost": -total[good],
                }
            )
        )
    if not kept:
        none = np.zeros(0, dtype=np.int64)
        return pd.DataFrame({"pair_a": none, "pair_b": none, "kind": none, "cost": none * 1.0})
    return pd.concat(kept, ignore_index=True)


def candidate_pairs(*graphs: FlowGraph) -> pd.DataFrame:
    """The link and skip-link detection pairs of the graphs (same detections), unique."""
    parts = []
    for g in graphs:
        e = g.links()
        parts.append(
            pd.DataFrame(
                {
                    "a": g.node_detection(g.tail[e]).astype(np.int64),
                    "b": g.node_detection(g.head[e]).astype(np.int64),
                    "n_missed": g.n_missed[e],
                    "kind": g.kind[e],
                }
            )
        )
    frame = pd.concat(parts, ignore_index=True).sort_values(["a", "b", "n_missed"], kind="stable")
    return frame.drop_duplicates(["a", "b"]).reset_index(drop=True)


# --------------------------------------------------------------------------- the LP


def assemble(generic: FlowGraph, pairs: pd.DataFrame, links: pd.DataFrame) -> MultiCommodityLP:
    """The multi-commodity LP of the generic graph (commodity 0) and the tracked commodities'
    corridors and links (see the module docstring)."""
    n = generic.n_detections
    i32 = np.int32
    n_commodities = int(pairs["commodity"].max()) if len(pairs) else 0
    det = pairs["det"].to_numpy().astype(i32)
    k = pairs["commodity"].to_numpy().astype(i32)
    start = np.searchsorted(k, np.arange(1, n_commodities + 1))
    local = np.arange(k.size) - start[k - 1]
    size = np.bincount(k - 1, minlength=n_commodities)
    # Node ids: the generic graph's, then per commodity source, sink, in/out per detection.
    offset = generic.n_nodes + np.concatenate([[0], np.cumsum(2 * size + 2)])[:-1].astype(i32)
    source, sink = offset, offset + 1
    node_in, node_out = offset[k - 1] + 2 + 2 * local, offset[k - 1] + 3 + 2 * local
    la, lb = links["pair_a"].to_numpy(), links["pair_b"].to_numpy()
    bypass = np.arange(1, n_commodities + 1, dtype=i32)
    no_det = np.full(n_commodities, -1, i32)
    g_tail_det = np.where(generic.tail >= 2, (generic.tail - 2) // 2, -1).astype(i32)
    g_head_det = np.where(generic.head >= 2, (generic.head - 2) // 2, -1).astype(i32)
    tail = np.concatenate([generic.tail, node_in, source[k - 1], node_out, node_out[la], source])
    head = np.concatenate([generic.head, node_out, node_in, sink[k - 1], node_in[lb], sink])
    cost = np.concatenate(
        [
            generic.cost,
            np.zeros(k.size),
            generic.cost[n + det],
            generic.cost[2 * n + det],
            links["cost"].to_numpy(dtype=float),
            np.zeros(n_commodities),
        ]
    )
    kind = np.concatenate(
        [
            generic.kind,
            np.full(k.size, EdgeKind.DETECTION),
            np.full(k.size, EdgeKind.ENTRY),
            np.full(k.size, EdgeKind.EXIT),
            links["kind"].to_numpy(),
            np.full(n_commodities, EdgeKind.RETURN),
        ]
    ).astype(np.int8)
    commodity = np.concatenate([np.zeros(generic.n_edges, i32), k, k, k, k[la], bypass])
    tail_det = np.concatenate([g_tail_det, det, no_det[k - 1], det, det[la], no_det])
    head_det = np.concatenate([g_head_det, det, det, no_det[k - 1], det[lb], no_det])
    upper = np.concatenate([generic.capacity, np.ones(cost.size - generic.n_edges)]).astype(float)
    n_nodes = generic.n_nodes + int(np.sum(2 * size + 2))
    n_vars = cost.size
    cols = np.arange(n_vars)
    conservation = sp.csr_matrix(
        (
            np.concatenate([np.ones(n_vars), -np.ones(n_vars)]),
            (np.concatenate([head, tail]), np.concatenate([cols, cols])),
        ),
        shape=(n_nodes, n_vars),
    )
    supply = np.zeros(n_nodes)
    supply[source], supply[sink] = -1.0, 1.0
    is_det = np.flatnonzero(kind == EdgeKind.DETECTION)
    capacity = sp.csr_matrix((np.ones(is_det.size), (tail_det[is_det], is_det)), shape=(n, n_vars))
    return MultiCommodityLP(
        cost=cost,
        upper=upper,
        conservation=conservation,
        supply=supply,
        capacity=capacity,
        commodity=commodity,
        kind=kind,
        tail_det=tail_det,
        head_det=head_det,
        tail=tail.astype(i32),
        head=head.astype(i32),
        n_generic=generic.n_edges,
    )


@dataclass(frozen=True)
class LPSolution:
    """The relaxation's optimum: ``flow`` (n_vars,), ``bound`` (nats), wall time inside the
    solver and in cvxpy's compilation (s)."""

    flow: np.ndarray
    bound: float
    solve_s: float
    compile_s: float


def solve_lp(lp: MultiCommodityLP, solver: str = "highs") -> LPSolution:
    """Solve the LP relaxation with cvxpy and ``solver`` (``highs`` or ``clarabel``).

    Raises
    ------
    ValueError
        For an unknown solver.
    SolverError
        When the solver does not report an optimum.
    """
    import cvxpy as cp

    if solver not in LP_SOLVERS:
        raise ValueError(f"unknown LP solver {solver!r}; choose from {', '.join(LP_SOLVERS)}")
    if lp.n_vars == 0:
        return LPSolution(np.zeros(0), 0.0, 0.0, 0.0)
    f = cp.Variable(lp.n_vars)
    problem = cp.Problem(
        cp.Minimize(lp.cost @ f),
        [
            lp.conservation @ f == lp.supply,
            lp.capacity @ f <= 1.0,
            f >= 0.0,
            f <= lp.upper,
        ],
    )
    options = {"highs_options": {"output_flag": False}} if solver == "highs" else {}
    start = time.perf_counter()
    problem.solve(solver=LP_SOLVERS[solver], **options)
    wall = time.perf_counter() - start
    if problem.status != cp.OPTIMAL:
        raise SolverError(f"cvxpy {LP_SOLVERS[solver]}: status {problem.status}")
    solve_s = float(problem.solver_stats.solve_time or wall)
    flow = np.clip(np.asarray(f.value, dtype=float), 0.0, lp.upper)
    return LPSolution(flow, float(problem.value), solve_s, max(wall - solve_s, 0.0))


def fractional_edges(flow: np.ndarray) -> np.ndarray:
    """Which edge flows are not within :data:`flowtrack.solvers.INTEGRALITY_TOL` of an integer."""
    return np.abs(flow - np.round(flow)) > INTEGRALITY_TOL


# --------------------------------------------------------------------------- rounding


def _heaviest_paths(lp: MultiCommodityLP, flow: np.ndarray, n_commodities: int):
    """Each tracked commodity's path following its largest out-flow; (edges, bottleneck)."""
    tracked = np.flatnonzero(lp.commodity > 0)
    by_tail = tracked[np.lexsort((tracked, lp.tail[tracked]))]
    tails = lp.tail[by_tail]
    bypass = np.flatnonzero((lp.kind == EdgeKind.RETURN) & (lp.commodity > 0))
    paths = []
    for k in range(n_commodities):
        node, edges, weight = lp.tail[bypass[k]], [], np.inf
        while node != lp.head[bypass[k]]:
            lo, hi = np.searchsorted(tails, node, "left"), np.searchsorted(tails, node, "right")
            out = by_tail[lo:hi]
            e = out[int(np.argmax(flow[out]))]
            edges.append(e)
            weight = min(weight, flow[e])
            node = lp.head[e]
        paths.append((np.array(edges, dtype=np.int64), float(weight)))
    return paths


def round_solution(
    lp: MultiCommodityLP, flow: np.ndarray, generic: FlowGraph, solver: str | None = None
) -> np.ndarray:
    """A feasible integral flow near the LP's ``flow`` (the repair of the module docstring).

    ``solver`` is the integer min-cost flow backend for the new-vehicle commodity
    (:func:`flowtrack.solvers.solve_flow`; default the preferred one).
    """
    n = generic.n_detections
    n_commodities = int(lp.commodity.max(initial=0))
    rounded = np.zeros(lp.n_vars, dtype=np.int64)
    taken = np.zeros(n, dtype=bool)
    bypass = np.flatnonzero((lp.kind == EdgeKind.RETURN) & (lp.commodity > 0))
    exit_of = {
        (int(c), int(d)): e
        for e, c, d in zip(
            np.flatnonzero((lp.kind == EdgeKind.EXIT) & (lp.commodity > 0)),
            lp.commodity[(lp.kind == EdgeKind.EXIT) & (lp.commodity > 0)],
            lp.tail_det[(lp.kind == EdgeKind.EXIT) & (lp.commodity > 0)],
            strict=True,
        )
    }
    paths = _heaviest_paths(lp, flow, n_commodities)
    order = sorted(range(n_commodities), key=lambda k: (-paths[k][1], k))
    for k in order:
        edges = paths[k][0]
        dets = lp.tail_det[edges[lp.kind[edges] == EdgeKind.DETECTION]]
        clash = np.flatnonzero(taken[dets])
        if clash.size:
            # Cut before the first taken detection and exit at the last free one.
            stop = int(np.flatnonzero(lp.kind[edges] == EdgeKind.DETECTION)[clash[0]])
            edges = edges[: max(stop - 1, 0)]
            if edges.size:
                last = int(lp.tail_det[edges[-1]])
                edges = np.append(edges, exit_of[(k + 1, last)])
        if edges.size == 0 or lp.kind[edges[0]] == EdgeKind.RETURN or lp.cost[edges].sum() >= 0:
            rounded[bypass[k]] = 1
            continue
        rounded[edges] = 1
        taken[lp.tail_det[edges[lp.kind[edges] == EdgeKind.DETECTION]]] = True
    # Index −1 (a source or sink) reads the appended False.
    blocked = np.append(taken, False)
    free = ~blocked[lp.tail_det[: lp.n_generic]] & ~blocked[lp.head_det[: lp.n_generic]]
    keep = np.flatnonzero(free)
    sub = solve_flow(Network.subset(generic, keep), solver)
    rounded[keep] = sub.flow
    return rounded


def solution_labels(lp: MultiCommodityLP, flow: np.ndarray, generic: FlowGraph):
    """Track of each detection from an integral LP flow and each track's score (nats).

    Tracked commodity ``k`` is track ``k − 1``; the new-vehicle commodity's tracks follow,
    numbered by :func:`flowtrack.graph.track_labels`. Returns (labels, scores by label).
    """
    n = generic.n_detections
    n_commodities = int(lp.commodity.max(initial=0))
    labels = np.full(n, -1, dtype=np.int64)
    generic_flow = flow[: lp.n_generic]
    new = track_labels(generic, generic_flow)
    labels[new >= 0] = n_commodities + new[new >= 0]
    scores = track_scores(generic, generic_flow, new)
    scores.index = scores.index + n_commodities
    used = np.flatnonzero((flow > 0) & (lp.commodity > 0))
    dets = used[lp.kind[used] == EdgeKind.DETECTION]
    labels[lp.tail_det[dets]] = lp.commodity[dets] - 1
    tracked = pd.Series(-lp.cost[used]).groupby(lp.commodity[used] - 1).sum()
    bypassed = tracked.index[~np.isin(tracked.index, np.unique(lp.commodity[dets] - 1))]
    return labels, pd.concat([tracked.drop(bypassed), scores]).sort_index()


# --------------------------------------------------------------------------- the tracker


class MultiCommodityTracker:
    """Track vehicles with the paper's multi-commodity LP (see the module docstring).

    Parameters
    ----------
    model : LinkModel, optional
        The shared link likelihood's parameters; ``LinkModel()`` if omitted.
    solver : str
        LP backend: ``"highs"`` (default, dual simplex) or ``"clarabel"`` (interior point).
    max_skip : int
        Most sensors a link may skip (missed detections), 0–8. Default 3.
    n_passes : int
        Passes of the first single-commodity solve (:class:`flowtrack.flow.FlowTracker`).
        Default 3.
    corridor_s : float
        Half width of a tracked commodity's corridor around its first-pass passing times, s.
        Default 2.
    extend_m : float
        Reach of a corridor beyond its track's first and last detection, m. Default 30.
    min_detections : int
        Chain detections a first-pass track needs to become a tracked commodity. Default 3.
    calibrate_clocks : bool
        Sensor calibration of the first solve (its clock offsets and strength gains; its
        corrected times and strengths are used). Default True.
    max_detections : int
        Larger inputs are refused (``ValueError``). Default :data:`MAX_DETECTIONS`.

    Attributes
    ----------
    result_ : Result
        :func:`flowtrack.tracks.build_result` of the rounded solution (satellites attached).
    labels_ : int64 array (n_detections,)
        Track of each detection, −1 false.
    satellite_ : bool array (n_detections,)
    lp_ : MultiCommodityLP
    graph_ : FlowGraph
        The new-vehicle commodity's graph (its edges are the LP's first ``lp_.n_generic``).
    lp_flow_ : float array (n_vars,)
        The relaxation's optimal flow.
    flow_ : int64 array (n_vars,)
        The rounded integral flow.
    lp_bound_ : float
        The relaxation's optimum, nats (a lower bound on every integral solution).
    objective_ : float
        The rounded solution's cost, nats (``≥ lp_bound_``).
    gap_ : float
        ``(objective_ − lp_bound_) / |lp_bound_|`` (0 when the bound is 0).
    fractional_ : dict
        ``edges``: fractional edge flows of the relaxation; ``share``: their fraction of the
        edges with positive flow; ``commodities``: tracked commodities with a fractional edge.
    commodities_ : dict
        ``tracked`` (K), ``variables``, ``conservation_rows``, ``capacity_rows``,
        ``corridor_detections`` (Σ over commodities), ``tracked_links``.
    initial_ : FlowTracker
        The first single-commodity solve.
    timings_ : dict
        Wall time, s: ``initial`` (the first solve), ``build`` (generic graph, corridors,
        commodity costs, LP assembly), ``compile`` (cvxpy), ``solve`` (inside the LP
        solver), ``round``, ``result``, ``total``.
    """

    def __init__(
        self,
        model: LinkModel | None = None,
        solver: str = "highs",
        max_skip: int = 3,
        n_passes: int = 3,
        corridor_s: float = 2.0,
        extend_m: float = 30.0,
        min_detections: int = 3,
        calibrate_clocks: bool = True,
        max_detections: int = MAX_DETECTIONS,
    ):
        self.model = model
        self.solver = solver
        self.max_skip = max_skip
        self.n_passes = n_passes
        self.corridor_s = corridor_s
        self.extend_m = extend_m
        self.min_detections = min_detections
        self.calibrate_clocks = calibrate_clocks
        self.max_detections = max_detections

    def fit(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> MultiCommodityTracker:
        """Track the detections (one window: the whole input).

        Parameters
        ----------
        detections : DataFrame
            The contract's detections (:func:`flowtrack.io.read_detections`).
        layout : Layout or DataFrame
            The sensor geometry, or the sensors table it is built from.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            For an unknown solver.
        InputTooLarge
            For more than ``max_detections`` detections.
        """
        if self.solver not in LP_SOLVERS:
            raise ValueError(
                f"unknown LP solver {self.solver!r}; choose from {', '.join(LP_SOLVERS)}"
            )
        if len(detections) > self.max_detections:
            raise InputTooLarge(
                f"method lp solves its input as one window and takes at most "
                f"{self.max_detections} detections (got {len(detections)}); cut a slice "
                "(a few minutes of a road) or use --method flow"
            )
        if not isinstance(layout, Layout):
            layout = Layout.from_frame(layout)
        model = self.model or LinkModel()
        begin = time.perf_counter()
        initial = FlowTracker(
            model,
            max_skip=self.max_skip,
            n_passes=self.n_passes,
            calibrate_clocks=self.calibrate_clocks,
        ).fit(detections, layout)
        self.initial_ = initial
        features = initial.features_
        chain = initial.chain_labels_.astype(np.int64)
        initialised = time.perf_counter()

        prior = DetectionPrior(features, layout, model)
        log_null = detection_null_density(model, features, layout, prior)
        generic = build_graph(
            detections,
            layout,
            model,
            max_skip=self.max_skip,
            window=initial.graph_.window,
            predictor=prior,
            features=features,
            log_null=log_null,
        )
        length = np.bincount(chain[chain >= 0]) if (chain >= 0).any() else np.zeros(0, int)
        labels = np.flatnonzero(length >= int(self.min_detections))
        pairs = corridors(features, layout, chain, labels, self.corridor_s, self.extend_m)
        predictor = CommodityPredictor(features, layout, model, chain, labels, pairs)
        candidates = candidate_pairs(generic, initial.graph_)
        links = commodity_links(model, features, predictor, pairs, candidates, generic, log_null)
        lp = assemble(generic, pairs, links)
        built = time.perf_counter()

        relaxed = solve_lp(lp, self.solver)
        solved = time.perf_counter()
        flow = round_solution(lp, relaxed.flow, generic)
        rounded = time.perf_counter()

        labels_, scores = solution_labels(lp, flow, generic)
        track = TrackPredictor(features, layout, model, labels_, speed_mps=prior.speed_mps)
        n = len(features)
        empty = np.zeros(0, dtype=np.int64)
        self.labels_, self.satellite_ = absorb_satellites(
            model, features, layout, track, labels_, scores, empty, np.arange(n)
        )
        self.result_ = build_result(
            detections, features, self.labels_, layout.n_lanes, satellite=self.satellite_
        )
        done = time.perf_counter()

        self.lp_, self.lp_flow_, self.flow_, self.graph_ = lp, relaxed.flow, flow, generic
        self.lp_bound_ = relaxed.bound
        self.objective_ = lp.objective(flow)
        self.gap_ = (
            (self.objective_ - self.lp_bound_) / abs(self.lp_bound_) if self.lp_bound_ else 0.0
        )
        frac = fractional_edges(relaxed.flow)
        positive = int(np.sum(relaxed.flow > INTEGRALITY_TOL))
        self.fractional_ = {
            "edges": int(frac.sum()),
            "share": float(frac.sum() / positive) if positive else 0.0,
            "commodities": int(np.unique(lp.commodity[frac & (lp.commodity > 0)]).size),
        }
        self.commodities_ = {
            "tracked": int(labels.size),
            "variables": lp.n_vars,
            "conservation_rows": int(lp.conservation.shape[0]),
            "capacity_rows": int(lp.capacity.shape[0]),
            "corridor_detections": len(pairs),
            "tracked_links": len(links),
        }
        self.timings_ = {
            "initial": initialised - begin,
            "build": built - initialised,
            "compile": relaxed.compile_s,
            "solve": relaxed.solve_s,
            "round": rounded - solved,
            "result": done - rounded,
            "total": done - begin,
        }
        return self

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_
