"""The global tracker: one min-cost circulation over the time-space graph of a window.

:class:`FlowTracker` builds :func:`flowtrack.graph.build_graph` over all the detections it
is given (one window) and solves it to optimality with a :mod:`flowtrack.solvers` backend.
It outputs a track label per detection; :mod:`flowtrack.tracks` turns labels into the
contract's result tables.

Iterative re-weighting: the first pass prices every link from its source detection alone;
each further pass rebuilds the graph with a :class:`flowtrack.predictors.TrackPredictor` made
from the previous pass's tracks (each link priced from its source's causal track state) and
solves again, until the labels stop changing or ``n_passes`` is reached.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from flowtrack import clocks, satellites
from flowtrack.costs import LinkModel
from flowtrack.features import detection_features
from flowtrack.graph import build_graph, track_labels, track_scores
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor
from flowtrack.solvers import solve_flow


def _changed(old: np.ndarray | None, new: np.ndarray) -> int:
    """Detections whose track differs, comparing tracks by their members, not their numbers."""
    if old is None:
        return int(new.size)

    def first_member(labels):
        index = pd.Series(np.arange(labels.size)).groupby(labels).transform("min").to_numpy()
        return np.where(labels >= 0, index, -1)

    return int(np.sum(first_member(old) != first_member(new)))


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
        After each pass, estimate every sensor's clock offset from the tracks
        (:mod:`flowtrack.clocks`) and remove it from the detection times of the next pass and
        of the result. Default True.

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
        :func:`flowtrack.features.detection_features` of the detections, times corrected by
        ``clock_offsets_``.
    clock_offsets_ : float array (n_sensors,)
        Estimated clock offset of each sensor, s (0 where not estimated or not significant).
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
        calibrate_clocks: bool = True,
    ):
        self.model = model
        self.solver = solver
        self.max_skip = max_skip
        self.window = window
        self.n_passes = n_passes
        self.calibrate_clocks = calibrate_clocks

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
        self.features_ = raw
        self.clock_offsets_ = np.zeros(layout.n_sensors)
        features_s = time.perf_counter() - start
        predictor, chain, rows = None, None, []
        for _ in range(max(int(self.n_passes), 1)):
            start = time.perf_counter()
            graph = build_graph(
                detections,
                layout,
                model,
                max_skip=self.max_skip,
                window=self.window,
                predictor=predictor,
                features=self.features_,
            )
            built = time.perf_counter()
            solution = solve_flow(graph, self.solver)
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
            chain, self.graph_, self.solution_ = new, graph, solution
            if self.calibrate_clocks:
                self.clock_offsets_ = clocks.estimate_offsets(raw, chain, layout.n_sensors)
                self.features_ = clocks.corrected_features(raw, self.clock_offsets_)
            predictor = TrackPredictor(self.features_, layout, model, chain)
            labels = self._absorb(model, layout, predictor, graph, solution, chain)
            if changed == 0:
                break
        self.passes_ = pd.DataFrame(rows)
        self.build_time_s_ = features_s + float(self.passes_["build_s"].sum())
        self.solve_time_s_ = float(self.passes_["solve_s"].sum())
        self.labels_ = labels
        self.chain_labels_ = chain
        self.n_tracks_ = int(np.unique(self.labels_[self.labels_ >= 0]).size)
        self.objective_ = self.solution_.objective
        return self

    def _absorb(self, model, layout, predictor, graph, solution, chain):
        """Attach split and far-line satellites to the chains (:mod:`flowtrack.satellites`)."""
        lane = np.argmax(predictor.lane_prob(np.arange(len(chain))), axis=1)
        candidates = pd.concat(
            [
                satellites.split_candidates(model, self.features_),
                satellites.far_candidates(model, self.features_, layout, predictor.speed_mps, lane),
            ],
            ignore_index=True,
        )
        scores = track_scores(graph, solution.flow, chain)
        labels, self.satellite_ = satellites.absorb(chain, candidates, scores)
        return labels

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_
