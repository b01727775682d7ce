"""One entry point for every tracking method: :func:`solve` and the method registry.

A method is a small record naming the estimator class that implements it (imported only
when used, so an optional solver's missing dependency never breaks ``import flowtrack``);
:data:`METHODS` is the registry, in preference order. Every estimator follows the same
convention: ``Tracker(**options).fit(detections, layout)`` returns itself with ``result_``
(a :class:`flowtrack.io.Result`) and ``timings_``, a dict of wall times in seconds.

``timings_`` holds at least ``build``, ``solve`` and ``total``, so methods can be compared
stage by stage (:mod:`flowtrack.compare`); each estimator may add finer keys of its own.

``build``
    Turning detections into what the method optimises over. Flow: the time-space graphs
    (graph building and pricing, summed over windows and passes or sweeps, with the sweeps'
    track predictors); KM: the detection features
    and the pre-filter.
``solve``
    The optimisation itself. Flow: the min-cost flow solver, summed over windows and sweeps;
    KM: the sensor-by-sensor association with its Kalman updates.
``total``
    The whole ``fit``, including what neither stage covers (features of the windowed flow,
    clock calibration, the result tables), so ``build + solve <= total`` up to parallel
    windows (``n_jobs = 2``, where build and solve add both processes' time).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module

import pandas as pd

from flowtrack.io import Result
from flowtrack.layout import Layout


@dataclass(frozen=True)
class Method:
    """A tracking method: its name, the class implementing it and a one-line description."""

    name: str
    module: str
    cls: str
    description: str

    def load(self) -> type:
        """The estimator class (imports its module)."""
        return getattr(import_module(self.module), self.cls)


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "flow",
            "flowtrack.windows",
            "WindowedFlowTracker",
            "the global min-cost flow over the time-space graph, solved in sliding windows",
        ),
        Method(
            "km",
            "flowtrack.km",
            "KMTracker",
            "the paper's one-hop Kuhn-Munkres association with a CV/CA Kalman filter",
        ),
        Method(
            "lp",
            "flowtrack.multicommodity",
            "MultiCommodityTracker",
            "the paper's multi-commodity LP for difficult congested slices (one window, "
            "at most 40,000 detections)",
        ),
    )
}
"""Registered methods, in preference order."""


def tracker(method: str = "flow", **options):
    """An unfitted estimator for ``method`` with ``options`` as its parameters.

    Raises
    ------
    ValueError
        For an unknown method or an option the method does not take.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    cls = METHODS[method].load()
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"method {method!r}: {exc}") from exc


def solve(
    detections: pd.DataFrame,
    sensors: pd.DataFrame | Layout,
    method: str = "flow",
    **options,
) -> Result:
    """Rebuild the vehicles' tracks from detections.

    Parameters
    ----------
    detections : DataFrame
        The contract's detections (``det_id, sensor_id, t_on, t_off`` s, ``strength_nT``,
        ``side``), as read by :func:`flowtrack.io.read_detections`.
    sensors : DataFrame or Layout
        The sensor layout (``sensor_id, x_m, y_m[, line]``, metres) or its geometry.
    method : str
        A name in :data:`METHODS` (``"flow"``, the default, ``"km"`` or ``"lp"``).
    **options
        Parameters of the method's estimator (e.g. ``window_s=60`` for ``"flow"``,
        ``motion="ca"`` for ``"km"``, ``solver="clarabel"`` for ``"lp"``).

    Returns
    -------
    Result
        ``assignments``, ``tracks`` and ``trajectories`` as the contract defines them.
    """
    return tracker(method, **options).fit(detections, sensors).result_
