"""Run tracking methods on a case with ground truth and score them: the accuracy benchmarks'
common step (``bench_accuracy``, ``bench_sweep``, ``bench_ngsim``)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack.compare import SCORES

COLUMNS = ["detections", *SCORES, "seconds"]
"""What a run's row holds besides its case keys and method, in table order."""


VARIANTS = {
    "km-clocks": ("km", {"calibrate_clocks": True}),
    "flow-1sweep": ("flow", {"n_passes": 1, "calibrate_clocks": False}),
    "flow-1pass": ("flow", {"n_passes": 1}),
    "flow-2pass": ("flow", {"n_passes": 2}),
    "flow-4pass": ("flow", {"n_passes": 4}),
    "flow-one-offset": ("flow", {"clock_memory": None}),
    "flow-no-exchanges": ("flow", {"exchanges": False}),
    "flow-no-follow": ("flow", {"model": {"follow_speed_mps": 0.0}}),
    "flow-no-gains": ("flow", {"calibrate_gains": False}),
    "flow-no-keep": ("flow", {"model": {"keep_nats": 0.0}}),
    "flow-calibrate-once": ("flow", {"recalibrate": False}),
    "flow-break-1e-4": ("flow", {"model": {"p_break": 1e-4}}),
    "flow-break-1e-2": ("flow", {"model": {"p_break": 1e-2}}),
    "km-break-1e-3": ("km", {"model": {"p_break": 1e-3}}),
    "km-break-1e-4": ("km", {"model": {"p_break": 1e-4}}),
}
"""Benchmark names for a registered method with other options: ``km-clocks`` is the paper's
KM given the flow method's sensor calibration (clock offsets and strength gains), so that
only the optimisation (and the break
prior) differs; ``flow-1pass``, ``flow-2pass`` and ``flow-4pass`` are the flow with other
numbers of re-weighting sweeps than its three, to show what each buys, and ``flow-1sweep``
one sweep with nothing calibrated (``flowtrack solve --sweeps 1``); ``flow-one-offset``
the flow with one clock offset per sensor (no moving offsets, :mod:`flowtrack.clocks`);
``flow-no-exchanges`` the flow without the tail exchanges in its last sweep
(:mod:`flowtrack.exchanges`); ``flow-no-follow`` the flow without predicting slow vehicles from
their leaders' tracks (``LinkModel.follow_speed_mps`` 0, not its 15 m/s); ``flow-no-gains``
the flow without the sensors' strength gains calibrated (:mod:`flowtrack.gains`);
``flow-no-keep`` the flow whose sweeps do not favour the previous sweep's links
(``LinkModel.keep_nats`` 0, not its 0.5); ``flow-calibrate-once`` the flow whose sensors are
calibrated from the clock sweep's tracks alone (``recalibrate=False``), not again from each
sweep's before the next;
``flow-break-*`` and ``km-break-*`` a method with another break
prior (``LinkModel.p_break``; the flow's default is 1e-3, KM's
:data:`flowtrack.km.KM_P_BREAK`), a ``model`` dict being the :class:`LinkModel` defaults
with those values."""


def known_methods(names: str) -> list[str]:
    """The methods of a comma-separated list that :data:`flowtrack.solve.METHODS` registers
    (or :data:`VARIANTS` names); the others are skipped with a message, so a method added to
    the registry (e.g. ``lp``) is benchmarked without touching the scripts."""
    from flowtrack.solve import METHODS

    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = [*METHODS, *VARIANTS]
    for name in wanted:
        if name not in known:
            print(f"skipping method {name!r}: not registered ({', '.join(known)})", flush=True)
    return [n for n in wanted if n in known]


def score_case(folder: Path, method: str, **options) -> dict:
    """Track the case in ``folder`` with ``method`` (default options unless given) and score
    it against the case's truth: :data:`SCORES`, ``detections``, ``seconds`` (wall time of
    the tracker's fit, s) and ``assigned_twice`` (detections in more than one assignment
    row; 0 for a valid result)."""
    from flowtrack import io, metrics, solve
    from flowtrack.costs import LinkModel

    folder = Path(folder)
    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    truth = io.read_truth(folder)
    base, variant = VARIANTS.get(method, (method, {}))
    if isinstance(variant.get("model"), dict):
        variant = {**variant, "model": LinkModel(**variant["model"])}
    start = time.perf_counter()
    tracker = solve.tracker(base, **{**variant, **options}).fit(detections, sensors)
    seconds = time.perf_counter() - start
    result = tracker.result_
    scores = metrics.evaluate(result, truth, sensors=sensors, detections=detections).to_dict()
    return {
        "method": method,
        "detections": len(detections),
        "seconds": seconds,
        "assigned_twice": int(result.assignments["det_id"].duplicated().sum()),
        **{k: scores[k] for k in SCORES},
    }


def identity_error_ratio(frame: pd.DataFrame, by: list[str], method: str = "flow") -> pd.Series:
    """``method``'s identity errors (1 − IDF1) as a fraction of KM's, per group of ``by``
    (rows: one per case and method, with ``method`` and ``idf1`` columns)."""
    idf1 = frame.pivot_table(index=by, columns="method", values="idf1", aggfunc="mean", sort=False)
    if method not in idf1 or "km" not in idf1:
        return pd.Series(np.nan, index=idf1.index, name=f"{method}/km id errors")
    return ((1.0 - idf1[method]) / (1.0 - idf1["km"])).rename(f"{method}/km id errors")


def summarise(runs: pd.DataFrame, by: list[str]) -> dict:
    """Print the mean per ``by`` and method over the runs (rows of :func:`score_case` with
    ``by`` columns) and flow's identity errors as a fraction of KM's; return both as the
    JSON fields ``mean`` and ``flow_over_km_identity_errors``."""
    mean = runs.groupby([*by, "method"], sort=False)[COLUMNS].mean()
    print("\nMean over seeds")
    print_table(mean)
    ratio = identity_error_ratio(runs, by)
    print("\nflow's identity errors (1 - IDF1) as a fraction of KM's")
    print_table(ratio.to_frame())
    return {
        "mean": mean.reset_index().to_dict(orient="records"),
        # JSON has no NaN: null where the runs lack plain flow or KM.
        "flow_over_km_identity_errors": {
            k: (float(v) if np.isfinite(v) else None) for k, v in ratio.items()
        },
    }


def print_table(frame: pd.DataFrame) -> None:
    """Print a score table, floats to four decimals."""
    print(frame.to_string(float_format="{:.4f}".format), flush=True)
