"""The global tracker: one min-cost circulation over the time-space graph of a window.

:class:`FlowTracker` builds :func:`flowtrack.graph.build_graph` over all the detections it
is given (one window) and solves it to optimality with a :mod:`flowtrack.solvers` backend.
It outputs a track label per detection; :mod:`flowtrack.tracks` turns labels into the
contract's result tables.

Iterative re-weighting: the first pass prices every link from its source detection alone;
each further pass rebuilds the graph with a :class:`flowtrack.predictors.TrackPredictor` made
from the previous pass's tracks (each link priced from its source's causal track state) and
solves again, until the labels stop changing or ``n_passes`` is reached. After the last
pass, two tracks exchange their tails where their own re-predicted links prefer it
(:mod:`flowtrack.exchanges`): the passes cannot undo a swap that they price from the swapped
tracks themselves. The final flow is then no longer the last graph's optimum;
``objective_`` is its cost on that graph.

Clocks: the first pass runs on the raw times, and its tracks give each sensor's clock
offset (:mod:`flowtrack.clocks`); the further passes run on corrected times, the second
costed from the first's tracks (with one pass, a pass on corrected times from the bare
detections follows the clock pass). The first pass's tracks also give each sensor's strength
gain (:mod:`flowtrack.gains`), removed from the log strengths the further passes read.
Every further pass but the last measures both again (``recalibrate``): its tracks, decided
on better times, link where the clock pass's broke at a badly set clock, so the next pass
reads times corrected from them. :func:`solve_passes` is that loop on its own, for a caller
that solves windows (:mod:`flowtrack.windows`, which solves each window once per sweep,
costed from a predictor made from the previous sweep's tracks).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from flowtrack import calibration, clocks, satellites
from flowtrack.costs import LinkModel
from flowtrack.exchanges import exchange_tails
from flowtrack.features import detection_features
from flowtrack.graph import (
    DetectionPrior,
    FlowGraph,
    LinkPredictor,
    build_graph_links,
    detection_null_density,
    successor,
    track_labels,
    track_scores,
    travel_parts,
)
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor
from flowtrack.solvers import FlowSolution, objective, solve_flow


def track_changes(old: np.ndarray | None, new: np.ndarray) -> int:
    """Detections whose track differs between two labellings (all of them if ``old`` is
    None), comparing tracks by their members, not their numbers."""
    if old is None:
        return int(new.size)

    def first_member(labels):
        index = pd.Series(np.arange(labels.size)).groupby(labels).transform("min").to_numpy()
        return np.where(labels >= 0, index, -1)

    return int(np.sum(first_member(old) != first_member(new)))


@dataclass(frozen=True)
class Context:
    """Detections around a set of graph nodes that their scores need but that are no nodes:
    a window's neighbours in time (:mod:`flowtrack.windows`).

    The null densities, the satellites and the track predictions read every detection of
    ``features``; the graph holds only the ``nodes``.

    Attributes
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the nodes and their neighbours.
    nodes : int array
        Rows of ``features`` that are the graph's detections, in the graph's order.
    labels : int array (len(features),)
        Track of each neighbour decided already (−1: none; ignored for the nodes). New
        tracks are numbered from ``next_id``, which must exceed them.
    carried_labels : int array
        Track of each carried node (as ``carried`` orders them).
    next_id : int
    speed_mps : array (len(features),)
        Speed prior of every detection, m/s.
    """

    features: pd.DataFrame
    nodes: np.ndarray
    labels: np.ndarray
    carried_labels: np.ndarray
    next_id: int
    speed_mps: np.ndarray


@dataclass(frozen=True)
class Passes:
    """What :func:`solve_passes` found (see :class:`FlowTracker` for the attributes).

    ``chain`` and ``labels`` are per node, in the context's numbering: a carried node's
    track keeps its label, new tracks are ``next_id + 0, 1, …`` in the order of their first
    node; ``n_new`` is how many numbers were used. ``labels`` may name a neighbour's track
    (a satellite of a detection outside the graph).
    """

    graph: FlowGraph
    solution: FlowSolution
    chain: np.ndarray
    labels: np.ndarray
    satellite: np.ndarray
    n_new: int
    passes: pd.DataFrame


def solve_passes(
    features: pd.DataFrame,
    layout: Layout,
    model: LinkModel,
    *,
    solver: str | None = None,
    max_skip: int = 3,
    window: tuple[float, float] | None = None,
    n_passes: int = 3,
    carried: np.ndarray | None = None,
    context: Context | None = None,
    exchanges: bool = True,
    predictor: LinkPredictor | None = None,
    finish: bool = True,
) -> Passes:
    """The iterative re-weighting over one set of detections, then the satellites.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections (the nodes).
    layout, model, solver, max_skip, window, n_passes
        As for :class:`FlowTracker`.
    carried : array of int, optional
        Detections that start carried tracks (:func:`flowtrack.graph.build_graph`); they stay
        in their tracks (never attached elsewhere as satellites, never dissolved).
    context : Context, optional
        The detections around them; none if omitted.
    exchanges : bool
        After the last pass, make the tail exchanges between tracks that their own
        predictions prefer (:func:`flowtrack.exchanges.exchange_tails`); only where a pass
        was re-costed from tracks (``n_passes > 1``, or ``predictor`` given). Their time
        counts in the last pass's ``build_s``, their number in its ``exchanges``.
    predictor : LinkPredictor, optional
        What the first pass is costed from, over the context's rows (e.g. :class:`Rows` of a
        :class:`flowtrack.predictors.TrackPredictor` made from an earlier solution); the bare
        detections (:class:`flowtrack.graph.DetectionPrior`) if omitted.
    finish : bool
        After the last pass, the tail exchanges and the satellites. False: the chains
        alone, for a solution that only serves to cost a later one (no satellites).
    """
    n = len(features)
    carried = np.zeros(0, dtype=np.int64) if carried is None else np.asarray(carried)
    if context is None:
        context = Context(features, np.arange(n), np.full(n, -1), np.zeros(0, int), 0, None)
    nodes, around = context.nodes, context.features
    prior = DetectionPrior(around, layout, model, context.speed_mps)
    chain, labels, rows, candidates, reuse = None, None, [], None, None
    if predictor is None:
        predictor = prior
    else:
        candidates = satellites.candidates(model, around, layout, predictor)
    split = satellites.split_occupancy(model, features)
    n_passes = max(int(n_passes), 1)
    for k in range(n_passes):
        start = time.perf_counter()
        log_null = detection_null_density(model, around, layout, predictor, candidates)[nodes]
        graph, links = build_graph_links(
            features,  # read only to compute features, which are given
            layout,
            model,
            max_skip=max_skip,
            window=window,
            predictor=Rows(predictor, nodes),
            features=features,
            carried=carried,
            log_null=log_null,
            reuse=reuse,
            split=split,
        )
        built = time.perf_counter()
        solution = solve_flow(graph, solver)
        solved = time.perf_counter()
        new = track_labels(graph, solution.flow)
        changed = track_changes(chain, new)
        rows.append(
            {
                "objective": solution.objective,
                "n_tracks": int(new.max(initial=-1)) + 1,
                "changed": changed,
                "build_s": built - start,
                "solve_s": solved - built,
                "exchanges": 0,
            }
        )
        chain = new
        identity, fresh, labels = _identities(chain, carried, context)
        if changed == 0 or k == n_passes - 1:
            break
        costed_from_tracks = isinstance(predictor, TrackPredictor)
        predictor = _track_predictor(around, layout, model, labels, prior, predictor)
        # The next graph takes over the links of sources whose predictions did not change.
        reuse = (links, predictor.same_as_previous[nodes]) if costed_from_tracks else None
        # The next pass's null densities read the same features and predictor.
        candidates = satellites.candidates(model, around, layout, predictor)
    if not finish:
        nothing = np.zeros(nodes.size, dtype=bool)
        chain = labels[nodes]
        return Passes(graph, solution, chain, chain, nothing, int(fresh.size), pd.DataFrame(rows))
    # The last graph was costed from tracks: its exchanges can be judged the same way.
    if exchanges and not isinstance(predictor, DetectionPrior):
        start = time.perf_counter()
        flow, made = exchange_tails(
            graph, solution.flow, around, nodes, labels, layout, model, prior.speed_mps,
            log_null, split,
        )  # fmt: skip
        if made:
            total, total_int = objective(graph, flow)
            solution = replace(solution, flow=flow, objective=total, objective_int=total_int)
            chain = track_labels(graph, flow)
            identity, fresh, labels = _identities(chain, carried, context)
        rows[-1]["exchanges"] = made
        rows[-1]["build_s"] += time.perf_counter() - start
    # The satellites hang on the final tracks, predicted from themselves (they read no travel
    # times, so no leaders either).
    predictor = _track_predictor(around, layout, model, labels, prior, predictor, follow=False)
    scores = track_scores(graph, solution.flow, chain)
    scores.index = identity[scores.index.to_numpy()]
    absorbed, satellite = absorb_satellites(
        model, around, layout, predictor, labels, scores, nodes[carried], nodes
    )
    return Passes(
        graph,
        solution,
        labels[nodes],
        absorbed[nodes],
        satellite[nodes],
        int(fresh.size),
        pd.DataFrame(rows),
    )


def _track_predictor(around, layout, model, labels, prior, predictor, follow=True):
    """The tracks' predictor over ``around`` for ``labels``, taking over what it can from
    ``predictor`` when that is a :class:`TrackPredictor` too (``follow``: see it)."""
    previous = predictor if isinstance(predictor, TrackPredictor) else None
    return TrackPredictor(
        around, layout, model, labels, speed_mps=prior.speed_mps, previous=previous, follow=follow
    )


def _identities(chain, carried, context):
    """Track identities of a pass's chains: a carried node's track keeps its label, new
    tracks are numbered from ``context.next_id`` by first node. Returns the identity of
    each chain number, the chain numbers that are new, and every context row's label."""
    identity = np.full(int(chain.max(initial=-1)) + 1, -1, dtype=np.int64)
    identity[chain[carried]] = context.carried_labels
    fresh = np.flatnonzero(identity < 0)
    identity[fresh] = context.next_id + np.arange(fresh.size)
    labels = context.labels.copy()
    # Indexed only where a chain is: with every node false, ``identity`` is empty.
    in_chain = chain >= 0
    labels[context.nodes] = -1
    labels[context.nodes[in_chain]] = identity[chain[in_chain]]
    return identity, fresh, labels


class Rows:
    """A :class:`flowtrack.graph.LinkPredictor` over some of another one's detections:
    detection ``i`` is row ``rows[i]`` of ``predictor``'s."""

    def __init__(self, predictor: LinkPredictor, rows: np.ndarray):
        self.predictor, self.rows = predictor, np.asarray(rows)
        self.speed_mps = predictor.speed_mps[self.rows]

    def travel(self, source, dx_m):
        return self.predictor.travel(self.rows[source], dx_m)

    def travel_parts(self, source, dx_m):
        return travel_parts(self.predictor, self.rows[source], dx_m)

    def lane_prob(self, source):
        return self.predictor.lane_prob(self.rows[source])

    def signature(self, source, target, same_line):
        return self.predictor.signature(self.rows[source], self.rows[target], same_line)

    def successor(self, source):
        inner = successor(self.predictor, self.rows[source])
        if inner is None:
            return None
        inverse = np.full(int(self.rows.max(initial=-1)) + 1, -1, dtype=np.int64)
        inverse[self.rows] = np.arange(self.rows.size)
        # A successor outside these rows is no link here.
        known = (inner >= 0) & (inner < inverse.size)
        return np.where(known, inverse[np.where(known, inner, 0)], -1)


def absorb_satellites(model, features, layout, predictor, labels, scores, carried, nodes):
    """Attach split and far-line satellites to the chains, then give merged reports to their
    stronger member (:mod:`flowtrack.satellites`): any labelled detection may host, only
    nodes that are not carried may be attached.

    ``features`` are the detection rows, ``predictor`` the final tracks' predictions over
    them, ``labels`` the chains' tracks per row (−1 none), ``scores`` each track's
    log-likelihood ratio (nats, by label), ``carried`` and ``nodes`` rows; returns the new
    labels and the satellite mask (:func:`flowtrack.satellites.absorb`,
    :func:`flowtrack.satellites.swallowed`).
    """
    candidates = satellites.candidates(model, features, layout, predictor)
    attachable = np.zeros(len(labels), dtype=bool)
    attachable[nodes] = True
    attachable[carried] = False
    candidates = candidates[attachable[candidates["satellite"].to_numpy()]]
    # Tracks decided elsewhere, and carried ones, are never dissolved here.
    scores = scores.reindex(np.unique(labels[labels >= 0]), fill_value=np.inf)
    scores[np.unique(labels[carried])] = np.inf
    labels, satellite = satellites.absorb(labels, candidates, scores)
    labels = satellites.swallowed(model, features, layout, predictor, labels, satellite, attachable)
    return labels, satellite


class FlowTracker:
    """Track vehicles by solving the whole time-space graph as one min-cost circulation.

    Parameters
    ----------
    model : LinkModel, optional
        The shared link likelihood's parameters; ``LinkModel()`` if omitted.
    solver : str, optional
        A :data:`flowtrack.solvers.SOLVERS` name (``ortools``, ``networkx``, ``highs``,
        ``clarabel``); the first installed one if omitted.
    max_skip : int
        Most sensors of a lane's sequence a link may skip (missed detections). Default 3.
    window : (float, float), optional
        Time window ``(start, end)``, s; default the data's first and last ``t_on``.
    n_passes : int
        Solves at most, the first from bare detections, the others re-costed from the
        previous pass's tracks. Default 3; 1 turns re-weighting off.
    calibrate_clocks : bool
        Run the first pass on the raw times, estimate every sensor's clock offset from its
        tracks' chains (no satellites are attached in that pass; :mod:`flowtrack.clocks`)
        and remove it from the detection times of the other passes and of the result; the
        second pass is costed from the first's tracks. With ``n_passes = 1``, one pass on
        the corrected times from the bare detections follows. Default True.
    calibrate_gains : bool
        With ``calibrate_clocks``, also estimate every sensor's strength gain from the same
        first pass's chains (:mod:`flowtrack.gains`) and remove it from the log strengths the
        other passes read. Default True.
    recalibrate : bool
        With ``calibrate_clocks``, estimate the clocks (and gains) again from every pass on
        corrected times but the last, and correct the next pass's times by that estimate:
        tracks decided on better times measure the clocks better where they were badly set
        (:mod:`flowtrack.calibration`). Default True.
    clock_memory : int or None
        Vehicles at a sensor over which a clock offset that moves (NTP resets) is followed
        (:func:`flowtrack.clocks.estimate_offsets` ``memory``); None: one offset per
        sensor. Default :data:`flowtrack.clocks.MEMORY` (21).
    exchanges : bool
        After the last pass, exchange the tails of two tracks where the tracks' own
        predictions prefer it (:mod:`flowtrack.exchanges`: side-by-side vehicles whose tracks
        swapped). Default True; needs ``n_passes > 1``.

    Attributes
    ----------
    labels_ : int32 array (n_detections,)
        Track of each detection in input row order, 0, 1, … by first detection; −1 for a
        detection judged false.
    n_tracks_ : int
    objective_ : float
        Cost of the final flow on the last pass's graph, nats (``−`` the log-likelihood ratio
        of the tracks against all detections being false): the optimum, plus what the tail
        exchanges cost there.
    features_ : DataFrame
        :func:`flowtrack.features.detection_features` of the detections, times corrected by
        ``clock_offsets_``, log strengths by ``sensor_gains_``.
    clock_offsets_ : float array (n_sensors,)
        Estimated clock offset of each sensor, s (0 where not estimated or not significant;
        with ``clock_memory``, the median over the sensor's detections).
    sensor_gains_ : float array (n_sensors,)
        Estimated log gain of each sensor's strengths (dimensionless; 0 where not estimated,
        :func:`flowtrack.gains.estimate_gains`).
    detection_offsets_ : float array (n_detections,)
        The clock offset removed from each detection's times, s.
    graph_ : FlowGraph
    solution_ : FlowSolution
    build_time_s_, solve_time_s_ : float
        Wall time to build the graphs (features included) and to solve them, s, all passes
        (the clock pass included).
    timings_ : dict
        Wall time (s): ``features``, ``build`` (the graphs, all passes and the clock pass),
        ``solve`` (the solver, likewise) and ``total``, as :mod:`flowtrack.solve` defines them.
    chain_labels_ : int32 array
        The flow's own labels, before satellites were attached.
    satellite_ : bool array (n_detections,)
        Detections attached to a track as a split part, a far-line reading or a merged report
        whose stronger member it is (:mod:`flowtrack.satellites`); they are not part of the
        track's chain.
    passes_ : DataFrame
        One row per pass on corrected times (after the clock pass): ``objective`` (nats),
        ``n_tracks``, ``changed`` (detections whose track changed against the previous
        pass), ``build_s`` (the last pass's includes the tail exchanges), ``solve_s``,
        ``exchanges`` (tail exchanges made after the pass: only the last pass's can be
        nonzero).
    """

    def __init__(
        self,
        model: LinkModel | None = None,
        solver: str | None = None,
        max_skip: int = 3,
        window: tuple[float, float] | None = None,
        n_passes: int = 3,
        calibrate_clocks: bool = True,
        clock_memory: int | None = clocks.MEMORY,
        exchanges: bool = True,
        calibrate_gains: bool = True,
        recalibrate: bool = True,
    ):
        self.model = model
        self.solver = solver
        self.max_skip = max_skip
        self.window = window
        self.recalibrate = recalibrate
        self.n_passes = n_passes
        self.calibrate_clocks = calibrate_clocks
        self.calibrate_gains = calibrate_gains
        self.clock_memory = clock_memory
        self.exchanges = exchanges

    def fit(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> FlowTracker:
        """Track the detections.

        Parameters
        ----------
        detections : DataFrame
            The contract's detections (:func:`flowtrack.io.read_detections`).
        layout : Layout or DataFrame
            The sensor geometry, or the sensors table it is built from.

        Returns
        -------
        self
        """
        if not isinstance(layout, Layout):
            layout = Layout.from_frame(layout)
        model = self.model or LinkModel()
        start = time.perf_counter()
        raw = detection_features(detections, layout, model.effective_length_m)
        settings = {"solver": self.solver, "max_skip": self.max_skip, "window": self.window}
        features_s = time.perf_counter() - start
        stages, chain = [], None
        if self.calibrate_clocks:
            first = solve_passes(raw, layout, model, n_passes=1, finish=False, **settings)
            stages.append(first.passes)
            chain = first.chain
        self._calibrate(raw, chain, layout)
        n_passes, predictor = max(int(self.n_passes), 1), None
        if self.calibrate_clocks and n_passes > 1:
            # The clock pass is the re-weighting's first: the next is costed from its tracks,
            # though not held to its links, decided on the uncorrected times.
            predictor = TrackPredictor(self.features_, layout, model, first.chain, keep=False)
            n_passes -= 1
        # Recalibrating splits the passes: each one's chains calibrate the next.
        recalibrate = self.calibrate_clocks and self.recalibrate
        calls = n_passes if recalibrate else 1
        for call in range(calls):
            last = call == calls - 1
            found = solve_passes(
                self.features_,
                layout,
                model,
                n_passes=1 if recalibrate else n_passes,
                exchanges=bool(self.exchanges),
                predictor=predictor,
                finish=last,
                **settings,
            )
            stages.append(found.passes)
            if not last:
                self._calibrate(raw, found.chain, layout)
                predictor = TrackPredictor(self.features_, layout, model, found.chain)
        self.graph_, self.solution_ = found.graph, found.solution
        self.passes_ = pd.concat(stages[1:] if self.calibrate_clocks else stages, ignore_index=True)
        self.labels_, self.chain_labels_, self.satellite_ = (
            found.labels.astype(np.int32),
            found.chain.astype(np.int32),
            found.satellite,
        )
        every = pd.concat(stages, ignore_index=True)
        self.build_time_s_ = features_s + float(every["build_s"].sum())
        self.solve_time_s_ = float(every["solve_s"].sum())
        self.timings_ = {
            "features": features_s,
            "build": float(every["build_s"].sum()),
            "solve": self.solve_time_s_,
            "total": time.perf_counter() - start,
        }
        self.n_tracks_ = int(np.unique(self.labels_[self.labels_ >= 0]).size)
        self.objective_ = self.solution_.objective
        return self

    def _calibrate(self, raw: pd.DataFrame, chain: np.ndarray | None, layout: Layout) -> None:
        """Set the calibration's attributes from ``chain`` (:func:`calibration.calibrate`)."""
        cal = calibration.calibrate(
            raw, chain, layout.n_sensors, self.clock_memory, self.calibrate_gains
        )
        self.detection_offsets_, self.clock_offsets_, self.sensor_gains_, self.features_ = cal

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_
