"""The global tracker: one min-cost circulation over the time-space graph of a window.

:class:`FlowTracker` builds :func:`flowtrack.graph.build_graph` over all the detections it
is given (one window) and solves it to optimality with a :mod:`flowtrack.solvers` backend.
It outputs a track label per detection; :mod:`flowtrack.tracks` turns labels into the
contract's result tables.

Iterative re-weighting: the first pass prices every link from its source detection alone;
each further pass rebuilds the graph with a :class:`flowtrack.predictors.TrackPredictor` made
from the previous pass's tracks (each link priced from its source's causal track state) and
solves again, until the labels stop changing or ``n_passes`` is reached.
:func:`solve_passes` is that loop on its own, for a caller that solves windows
(:mod:`flowtrack.windows`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from flowtrack import satellites
from flowtrack.costs import LinkModel
from flowtrack.features import detection_features
from flowtrack.graph import FlowGraph, LinkPredictor, build_graph, track_labels, track_scores
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor
from flowtrack.solvers import FlowSolution, solve_flow


def _changed(old: np.ndarray | None, new: np.ndarray) -> int:
    """Detections whose track differs, comparing tracks by their members, not their numbers."""
    if old is None:
        return int(new.size)

    def first_member(labels):
        index = pd.Series(np.arange(labels.size)).groupby(labels).transform("min").to_numpy()
        return np.where(labels >= 0, index, -1)

    return int(np.sum(first_member(old) != first_member(new)))


@dataclass(frozen=True)
class Passes:
    """What :func:`solve_passes` found (see :class:`FlowTracker` for the attributes)."""

    graph: FlowGraph
    solution: FlowSolution
    chain: np.ndarray
    labels: np.ndarray
    satellite: np.ndarray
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
    prior: LinkPredictor | None = None,
    track_predictor=None,
) -> Passes:
    """The iterative re-weighting over one set of detections, then the satellites.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    layout, model, solver, max_skip, window, n_passes
        As for :class:`FlowTracker`.
    carried : array of int, optional
        Detections that start carried tracks (:func:`flowtrack.graph.build_graph`); they stay
        in their tracks (never attached elsewhere as satellites).
    prior : LinkPredictor, optional
        Predictions of the first pass; :class:`flowtrack.graph.DetectionPrior` if omitted.
    track_predictor : callable, optional
        ``track_predictor(chain_labels) → LinkPredictor`` for the later passes and the
        satellites; :class:`flowtrack.predictors.TrackPredictor` of the features if omitted.
    """
    if track_predictor is None:

        def track_predictor(chain):
            return TrackPredictor(features, layout, model, chain)

    predictor, chain, rows = prior, None, []
    for _ in range(max(int(n_passes), 1)):
        start = time.perf_counter()
        graph = build_graph(
            features,  # read only to compute features, which are given
            layout,
            model,
            max_skip=max_skip,
            window=window,
            predictor=predictor,
            features=features,
            carried=carried,
        )
        built = time.perf_counter()
        solution = solve_flow(graph, solver)
        solved = time.perf_counter()
        new = track_labels(graph, solution.flow)
        changed = _changed(chain, new)
        rows.append(
            {
                "objective": solution.objective,
                "n_tracks": int(new.max(initial=-1)) + 1,
                "changed": changed,
                "build_s": built - start,
                "solve_s": solved - built,
            }
        )
        chain = new
        predictor = track_predictor(chain)
        labels, satellite = _absorb(
            model, layout, features, predictor, graph, solution, chain, carried
        )
        if changed == 0:
            break
    return Passes(graph, solution, chain, labels, satellite, pd.DataFrame(rows))


def _absorb(model, layout, features, predictor, graph, solution, chain, carried):
    """Attach split and far-line satellites to the chains (:mod:`flowtrack.satellites`)."""
    lane = np.argmax(predictor.lane_prob(np.arange(len(chain))), axis=1)
    candidates = pd.concat(
        [
            satellites.split_candidates(model, features),
            satellites.far_candidates(model, features, layout, predictor.speed_mps, lane),
        ],
        ignore_index=True,
    )
    if carried is not None:
        candidates = candidates[~np.isin(candidates["satellite"].to_numpy(), carried)]
    scores = track_scores(graph, solution.flow, chain)
    return satellites.absorb(chain, candidates, scores)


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

    Attributes
    ----------
    labels_ : int32 array (n_detections,)
        Track of each detection in input row order, 0, 1, … by first detection; −1 for a
        detection judged false.
    n_tracks_ : int
    objective_ : float
        Cost of the optimum, nats (``−`` the log-likelihood ratio of the tracks against all
        detections being false).
    features_ : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    graph_ : FlowGraph
    solution_ : FlowSolution
    build_time_s_, solve_time_s_ : float
        Wall time to build the graphs (features included) and to solve them, s, all passes.
    chain_labels_ : int32 array
        The flow's own labels, before satellites were attached.
    satellite_ : bool array (n_detections,)
        Detections attached to a track as a split part or a far-line reading
        (:mod:`flowtrack.satellites`); they are not part of the track's chain.
    passes_ : DataFrame
        One row per pass: ``objective`` (nats), ``n_tracks``, ``changed`` (detections whose
        track changed against the previous pass), ``build_s``, ``solve_s``.
    """

    def __init__(
        self,
        model: LinkModel | None = None,
        solver: str | None = None,
        max_skip: int = 3,
        window: tuple[float, float] | None = None,
        n_passes: int = 3,
    ):
        self.model = model
        self.solver = solver
        self.max_skip = max_skip
        self.window = window
        self.n_passes = n_passes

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
        self.features_ = detection_features(detections, layout, model.effective_length_m)
        features_s = time.perf_counter() - start
        found = solve_passes(
            self.features_,
            layout,
            model,
            solver=self.solver,
            max_skip=self.max_skip,
            window=self.window,
            n_passes=self.n_passes,
        )
        self.graph_, self.solution_, self.passes_ = found.graph, found.solution, found.passes
        self.labels_, self.chain_labels_, self.satellite_ = (
            found.labels,
            found.chain,
            found.satellite,
        )
        self.build_time_s_ = features_s + float(self.passes_["build_s"].sum())
        self.solve_time_s_ = float(self.passes_["solve_s"].sum())
        self.n_tracks_ = int(np.unique(self.labels_[self.labels_ >= 0]).size)
        self.objective_ = self.solution_.objective
        return self

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_
