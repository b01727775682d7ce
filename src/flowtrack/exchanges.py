"""Tail exchanges: where two tracks took each other's vehicle, give each its own tail back.

The flow's costs are first order: a link is priced by its source's predictions alone. After
the re-weighting passes (:func:`flowtrack.flow.solve_passes`) those predictions come from
the previous solution's tracks, and a wrong solution can confirm itself: two vehicles side
by side in the two lanes pass each cross-section within a fraction of a second, and if
their tracks exchanged tails in the first pass, each track's Kalman state, strengths and
lane after the exchange point are the other vehicle's, so the next pass prices the swapped
links as the likelier ones. ``benchmarks/bench_errors.py`` found such swaps to be about
half of the detections the flow loses in free flow. (The predictor's lane was a majority of
the track's readings around the source, which hid the lane changes a swap needs; it is now
filtered, :func:`flowtrack.predictors.lane_filter`, and a swap pays for them.)

An exchange is a pair of the solution's links ``u → v`` (track A) and ``u' → w`` (track B)
such that ``u → w`` and ``u' → v`` are links of the graph too: A then goes on with B's tail
from ``w``, B with A's from ``v``. The graph's own costs price every exchange at ``Δ ≥ 0``
(the flow is optimal for them). Each exchange with ``Δ`` below ``max_cost`` is judged again
the way the next pass would judge it: the two tracks before and after the exchange, each
re-predicted from its own detections (:class:`flowtrack.predictors.TrackPredictor`, whose
states are causal), their links re-scored (:func:`flowtrack.graph.link_scores`, the fused
readings mixed in against the graph's null densities). An exchange that raises the two
tracks' log-likelihood is taken; per round, the best gains first and each track once.
The detections in tracks, the entries and the exits are the same before and after, so the
tracks' total changes by the links alone.

Only a stretch of each track around the exchange is re-scored, to bound the work: up to
``history`` chain detections up to ``u`` (and the track's decided detections before the
window, which start its state) and up to ``horizon`` from ``v`` (40 detections are 20
cross-sections, 300 m at 15 m spacing). Exchanges are judged only in steady traffic
(``min_speed_mps``): in queues a track's state says little about when its vehicle moves
on, and judged there, exchanges lowered IDF1 on ``bench_accuracy``'s ``stopgo`` cases in an
ad hoc run of an earlier release. In the gains release (ad hoc runs, not kept), judged at
every speed they raised ``stopgo``'s IDF1 from 0.8557 to 0.8639 on seeds 1–3 and from
0.9062 to 0.9109 on seeds 4–7 (seed 4 lost 0.011), left NGSIM at 15 m and 8 m within
0.0022 a case, and raised the grid shift on ``bench_windows``' 10-min case from 0.45 % to
0.54 %, past the issue's 0.5 %; above 5 m/s they gained nothing. Since windows look a whole
window ahead behind queues (:func:`flowtrack.windows._window_end`; the look-ahead release,
before the sweeps kept their links), judged at every speed they scored 0.8628 against
0.8581 on seeds 1–3 and 0.9095 against 0.9056 on seeds 4–7, and the 10-min case moved
0.44 % against 0.32 %, within the 0.5 %; but ``tests/test_windows.py``'s case moved 0.68 %
against 0.44 %, past it, SUMO's signal loses 0.004 (seed 1 0.9279
against 0.9374) and NGSIM moves by −0.0017 to +0.0012 a case (ad hoc runs, not kept).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack import costs
from flowtrack.costs import LinkModel
from flowtrack.graph import FlowGraph, link_scores
from flowtrack.layout import Layout
from flowtrack.predictors import STEADY_SPEED_MPS, TrackPredictor

MAX_COST = 8.0
"""Largest graph price (nats) of an exchange that is judged again. Chosen ad hoc among 5, 8
and 12 on ``bench_accuracy``'s ``free`` and ``dense`` cases of an earlier release (those runs
are not kept): dearer exchanges are won back by the re-scored stretch more often than they
are right."""

HISTORY = 16
"""Chain detections before the exchange point that start a re-predicted track's state."""

HORIZON = 40
"""Chain detections after the exchange point whose links are re-scored."""


def exchange_tails(
    graph: FlowGraph,
    flow: np.ndarray,
    features: pd.DataFrame,
    nodes: np.ndarray,
    labels: np.ndarray,
    layout: Layout,
    model: LinkModel,
    speed_mps: np.ndarray,
    log_null: np.ndarray,
    split: tuple[np.ndarray, np.ndarray],
    *,
    max_cost: float = MAX_COST,
    min_speed_mps: float = STEADY_SPEED_MPS,
    max_rounds: int = 2,
    history: int = HISTORY,
    horizon: int = HORIZON,
) -> tuple[np.ndarray, int]:
    """The solution ``flow`` with its profitable tail exchanges made (see the module).

    Parameters
    ----------
    graph, flow : FlowGraph, int array (n_edges,)
        The last pass's graph and its integral solution.
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the graph's detections and their
        neighbours (:class:`flowtrack.flow.Context`); ``nodes`` are the graph's rows of it.
    labels : int array (len(features),)
        Track of every row under ``flow`` (−1: none); a carried track's decided detections
        before the window carry its label, as its first node does.
    layout, model : Layout, LinkModel
    speed_mps : array (len(features),)
        Speed prior of every row, m/s (the passes' :class:`flowtrack.graph.DetectionPrior`).
    log_null : array (n_detections,)
        The graph's null densities (:func:`flowtrack.graph.detection_null_density`), log 1/s.
    split : (array, array)
        :func:`flowtrack.satellites.split_occupancy` of the graph's detections.
    max_cost : float
        Exchanges priced above this by the graph (nats) are not judged again.
    min_speed_mps : float
        Exchanges are judged only where the local speed of traffic (``speed_mps``) at both
        exchange points is at least this, m/s (default
        :data:`flowtrack.predictors.STEADY_SPEED_MPS`; see the module docstring).
    max_rounds : int
        Rounds of exchanges at most; a track is exchanged once per round.
    history, horizon : int
        Chain detections re-scored before and after an exchange point.

    Returns
    -------
    flow : int array (n_edges,)
        A feasible integral circulation on ``graph``: every exchange moves one unit from
        two links to two others with the same ends.
    n_exchanges : int
    """
    flow = np.asarray(flow).copy()
    n = graph.n_detections
    links = graph.links()
    src = graph.node_detection(graph.tail[links]).astype(np.int64)
    tgt = graph.node_detection(graph.head[links]).astype(np.int64)
    order = np.argsort(src * n + tgt, kind="stable")
    links, src, tgt = links[order], src[order], tgt[order]
    key = src * n + tgt
    if key.size == 0:
        return flow, 0

    def edge(a, b):
        """Edge index of the links ``a → b``, −1 where the graph has none."""
        want = np.asarray(a, dtype=np.int64) * n + np.asarray(b, dtype=np.int64)
        at = np.minimum(np.searchsorted(key, want), key.size - 1)
        return np.where(key[at] == want, links[at], -1)

    nodes, labels = np.asarray(nodes), np.asarray(labels)
    outside = np.ones(len(features), dtype=bool)
    outside[nodes] = False
    decided = np.flatnonzero(outside & (labels >= 0))
    t = features["t_on"].to_numpy()
    decided = decided[np.lexsort((t[decided], labels[decided]))]
    rows_by_label = _rows_by_label(decided, labels[decided])
    context = _Context(
        features, nodes, labels[nodes], rows_by_label, layout, model, speed_mps, log_null, split
    )
    done, changed = 0, None
    for _ in range(max(int(max_rounds), 0)):
        used = flow[links] > 0
        succ = np.full(n, -1, dtype=np.int64)
        pred = np.full(n, -1, dtype=np.int64)
        succ[src[used]], pred[tgt[used]] = tgt[used], src[used]
        chains = _Chains(succ, pred, flow[:n] > 0)
        track = chains.track
        alt = (succ[src] >= 0) & (pred[tgt] >= 0) & (succ[src] != tgt) & (track[src] != track[tgt])
        u, w, e_uw = src[alt], tgt[alt], links[alt]
        v, u2 = succ[u], pred[w]
        e_u2v = edge(u2, v)
        # Each exchange is found from both of its tracks; keep one.
        keep = (e_u2v >= 0) & (u < u2)
        if changed is not None:
            # An exchange between two tracks that the last round left alone was judged
            # then, at the same gain, and not taken: only the changed tracks' are new.
            keep &= changed[track[u]] | changed[track[u2]]
        u, v, u2, w, e_uw, e_u2v = (a[keep] for a in (u, v, u2, w, e_uw, e_u2v))
        e_uv, e_u2w = edge(u, v), edge(u2, w)
        price = graph.cost[e_uw] + graph.cost[e_u2v] - graph.cost[e_uv] - graph.cost[e_u2w]
        steady = (speed_mps[nodes[u]] >= min_speed_mps) & (speed_mps[nodes[u2]] >= min_speed_mps)
        near = (price < max_cost) & steady
        if not near.any():
            break
        u, v, u2, w = u[near], v[near], u2[near], w[near]
        e_uw, e_u2v, e_uv, e_u2w = e_uw[near], e_u2v[near], e_uv[near], e_u2w[near]
        gain = context.gains(graph, edge, chains, (u, v, u2, w), history, horizon)
        taken = np.zeros(n, dtype=bool)
        made = 0
        for i in np.argsort(-gain, kind="stable"):
            if not gain[i] > 0:
                break
            a, b = track[u[i]], track[u2[i]]
            if taken[a] or taken[b]:
                continue
            taken[a] = taken[b] = True
            flow[[e_uv[i], e_u2w[i]]] = 0
            flow[[e_uw[i], e_u2v[i]]] = 1
            made += 1
        done += made
        if made == 0:
            break
        changed = taken
    return flow, done


def _rows_by_label(rows: np.ndarray, label: np.ndarray) -> dict:
    """``rows`` grouped by their ``label``: label → array of rows, in the given order."""
    if rows.size == 0:
        return {}
    groups = pd.Series(label).groupby(label, sort=False).indices
    return {k: rows[at] for k, at in groups.items()}


class _Chains:
    """Each detection's track (its chain's first detection, −1: none) and position along it,
    and the chains laid out in order (``members``, track by track)."""

    def __init__(self, succ, pred, in_track):
        n = succ.size
        self.track = np.full(n, -1, dtype=np.int64)
        self.position = np.full(n, -1, dtype=np.int64)
        at = np.flatnonzero(in_track & (pred < 0))
        head, step = at.copy(), 0
        while at.size:
            self.track[at], self.position[at] = head, step
            going = succ[at] >= 0
            at, head = succ[at[going]], head[going]
            step += 1
        chained = np.flatnonzero(self.track >= 0)
        self.members = chained[np.lexsort((self.position[chained], self.track[chained]))]
        self.start = np.full(n, -1, dtype=np.int64)
        first = self.position[self.members] == 0
        self.start[self.members[first]] = np.flatnonzero(first)

    def stretch(self, node: int, lo: int, hi: int) -> np.ndarray:
        """Chain detections of ``node``'s track at positions ``position + [lo, hi)``."""
        base, p = self.start[self.track[node]], self.position[node]
        seg = self.members[base + max(p + lo, 0) : base + max(p + hi, 0)]
        return seg[self.track[seg] == self.track[node]]


class _Context:
    """What re-scoring a track needs beyond its chain: the rows around the graph."""

    def __init__(
        self, features, nodes, node_labels, rows_by_label, layout, model, speed, log_null, split
    ):
        self.features, self.nodes, self.node_labels = features, nodes, node_labels
        self.rows_by_label, self.layout, self.model = rows_by_label, layout, model
        self.speed, self.log_null, self.split = speed, log_null, split

    def gains(self, graph, edge, chains, exchange, history, horizon) -> np.ndarray:
        """Log-likelihood gain (nats) of each exchange, its two tracks re-predicted."""
        u, v, u2, w = exchange
        none = np.zeros(0, dtype=np.int64)
        rows, nodes_of, groups = [], [], []
        for i in range(u.size):
            pre = [chains.stretch(x, 1 - history, 1) for x in (u[i], u2[i])]
            tail = [chains.stretch(x, 0, horizon) for x in (v[i], w[i])]
            past = []
            for seg in pre:
                # The stretch reaches the window's start: the decided detections go first.
                label = self.node_labels[seg[0]] if chains.position[seg[0]] == 0 else -1
                found = self.rows_by_label.get(label, none) if label >= 0 else none
                past.append(np.asarray(found, dtype=np.int64)[-history:])
            # A and B as they are, then A and B with their tails exchanged.
            for k, (p, q) in enumerate(((0, 0), (1, 1), (0, 1), (1, 0))):
                chain = np.concatenate([pre[p], tail[q]])
                rows.append(np.concatenate([past[p], self.nodes[chain]]))
                nodes_of.append(np.concatenate([np.full(past[p].size, -1), chain]))
                groups.append(np.full(past[p].size + chain.size, 4 * i + k))
        rows, node_of = np.concatenate(rows), np.concatenate(nodes_of)
        group = np.concatenate(groups)
        virtual = self.features.iloc[rows].reset_index(drop=True)
        # Four versions of two tracks: no vehicle's leader is among them.
        predictor = TrackPredictor(
            virtual, self.layout, self.model, group, speed_mps=self.speed[rows], follow=False
        )
        link = np.flatnonzero((group[1:] == group[:-1]) & (node_of[:-1] >= 0))
        a, b = node_of[link], node_of[link + 1]
        on = node_of >= 0
        split = tuple(np.where(on, part[np.maximum(node_of, 0)], np.nan) for part in self.split)
        scores = link_scores(
            self.model,
            virtual,
            predictor,
            link,
            link + 1,
            graph.n_missed[edge(a, b)],
            np.zeros(rows.size),
            None,
            split,
        )
        total = costs.with_fused(
            self.model, scores["total"].to_numpy(), scores["fused"].to_numpy(), self.log_null[b]
        )
        per = np.bincount(group[link], weights=total, minlength=4 * u.size).reshape(-1, 4)
        return per[:, 2] + per[:, 3] - per[:, 0] - per[:, 1]
