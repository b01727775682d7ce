"""The global tracker: one min-cost circulation over the time-space graph of a window.

:class:`FlowTracker` builds :func:`flowtrack.graph.build_graph` over all the detections it
is given (one window) and solves it to optimality with a :mod:`flowtrack.solvers` backend.
It outputs a track label per detection; :mod:`flowtrack.tracks` turns labels into the
contract's result tables.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from flowtrack.costs import LinkModel
from flowtrack.features import detection_features
from flowtrack.graph import build_graph, track_labels
from flowtrack.layout import Layout
from flowtrack.solvers import solve_flow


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
        Wall time to build the graph (features included) and to solve it, s.
    """

    def __init__(
        self,
        model: LinkModel | None = None,
        solver: str | None = None,
        max_skip: int = 3,
        window: tuple[float, float] | None = None,
    ):
        self.model = model
        self.solver = solver
        self.max_skip = max_skip
        self.window = window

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
        self.graph_ = build_graph(
            detections,
            layout,
            model,
            max_skip=self.max_skip,
            window=self.window,
            features=self.features_,
        )
        self.build_time_s_ = time.perf_counter() - start
        start = time.perf_counter()
        self.solution_ = solve_flow(self.graph_, self.solver)
        self.solve_time_s_ = time.perf_counter() - start
        self.labels_ = track_labels(self.graph_, self.solution_.flow)
        self.n_tracks_ = int(self.labels_.max(initial=-1)) + 1
        self.objective_ = self.solution_.objective
        return self

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_
