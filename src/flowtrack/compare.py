"""Several tracking methods on one case with ground truth, side by side: :func:`compare`.

Each method of :data:`flowtrack.solve.METHODS` is fitted on the case's detections, scored
against its truth with :func:`flowtrack.metrics.evaluate` and timed by its own ``timings_``
(:mod:`flowtrack.solve`: ``build``, ``solve``, ``total``). One row per method.

Peak memory
    Each method is fitted in a fresh Python process (``multiprocessing``'s ``spawn``), so no
    method inherits another's memory. ``base_mib`` is that process's resident set just
    before the fit (interpreter, imports, the case), ``peak_mib`` its resident-set
    high-water mark during the fit (Linux: ``VmHWM`` of ``/proc/self/status``, reset just
    before the fit), MiB: everything the fit needed, C/C++ solvers included, on top of the
    base; ``peak_mib - base_mib`` is what the fit itself added at its peak. Where that reset
    is unavailable (not Linux) both are ``getrusage``'s ``ru_maxrss``, a high-water mark
    since the process started. Timings are wall times inside that process and are not
    affected by the measurement. A second process of the fit's own (``flow`` with
    ``n_jobs=2``) is not counted.

A script that calls :func:`compare` must guard its top level with
``if __name__ == "__main__":``, as ``spawn`` imports the main module in each new process.
"""

from __future__ import annotations

import inspect
import json
import math
import multiprocessing as mp
import resource
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

from flowtrack import io, metrics
from flowtrack.solve import METHODS, tracker

SCORES = (
    "idf1",
    "idp",
    "idr",
    "track_accuracy",
    "id_switches",
    "fragmentations",
    "false_tracks",
    "count_error",
    "speed_mae_mps",
)
"""The scores of a comparison (names of :class:`flowtrack.metrics.Scores`)."""

COLUMNS = ("method", *SCORES, "build_s", "solve_s", "total_s", "peak_mib", "base_mib")
"""Columns of :func:`compare`'s table, in order."""


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024  # kB
    raise OSError(f"no {field} in /proc/self/status")


def _max_rss_mib() -> float:
    # ru_maxrss is in KiB on Linux, in bytes on macOS.
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def _fit(method: str, params: dict, case: io.Case) -> tuple[io.Result, dict, float, float]:
    """Fit ``method`` on ``case`` (run in a fresh process): result, timings_, base, peak MiB."""
    estimator = tracker(method, **params)
    try:
        # Linux >= 4.0: reset the high-water mark so the peak is the fit's own, not that of
        # unpickling the case.
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        base, peak = _status_mib("VmRSS"), lambda: _status_mib("VmHWM")
    except OSError:
        base, peak = _max_rss_mib(), _max_rss_mib
    estimator.fit(case.detections, case.sensors)
    return estimator.result_, dict(estimator.timings_), base, peak()


def method_params(methods, window_s: float | None, options: dict) -> dict[str, dict]:
    """Each method's estimator parameters: its entry of ``options`` plus ``window_s`` (s)
    for the methods whose estimator takes one.

    Raises
    ------
    ValueError
        For a method not in :data:`flowtrack.solve.METHODS` (the message lists them) or an
        ``options`` key that is not one of ``methods``.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(
            f"unknown method{'s' * (len(unknown) > 1)} {', '.join(map(repr, unknown))}; "
            f"available: {', '.join(METHODS)}"
        )
    stray = [k for k in options if k not in methods]
    if stray:
        raise ValueError(f"options for {', '.join(stray)}, which are not among the methods")
    params = {}
    for m in methods:
        p = dict(options.get(m) or {})
        takes = inspect.signature(METHODS[m].load()).parameters
        if window_s is not None and "window_s" in takes:
            p.setdefault("window_s", float(window_s))
        params[m] = p
    return params


def compare(
    case_dir_or_case,
    methods=("flow", "km"),
    window_s: float | None = 60.0,
    out=None,
    **options,
) -> pd.DataFrame:
    """Fit, score and time several methods on one case with ground truth.

    Parameters
    ----------
    case_dir_or_case : path or flowtrack.io.Case
        A case folder in the data contract with its ``truth_*`` tables
        (:func:`flowtrack.io.read_case`), or such a case already read.
    methods : sequence of str
        Names in :data:`flowtrack.solve.METHODS`, in the order of the rows.
    window_s : float or None
        Window length, s, for the methods that solve in windows (``flow``); ``None`` keeps
        each one's default.
    out : path, optional
        Folder for ``compare.csv`` and ``compare.json`` (the table; JSON ``null`` for NaN),
        each method's result tables in ``OUT/<method>/`` (all written at once, atomically),
        and, when matplotlib is installed, ``time_space_<method>.png`` (the tracks over the
        detections, :func:`flowtrack.plot.result_time_space`) and ``error_view.png`` (the
        methods side by side over the truth, :func:`flowtrack.plot.error_view`).
    **options : dict
        Estimator parameters per method, keyed by its name, e.g. ``km={"motion": "ca"}`` or
        ``flow={"n_passes": 1}``.

    Returns
    -------
    DataFrame
        One row per method, columns :data:`COLUMNS`: the scores (definitions in
        :mod:`flowtrack.metrics`; ``speed_mae_mps`` m/s), ``build_s``, ``solve_s`` and
        ``total_s`` (wall time, s), ``peak_mib`` and ``base_mib`` (resident memory, MiB;
        see the module docstring).

    Raises
    ------
    ValueError
        For an unknown method (the message lists the available ones), a bad option, or a
        case without ground truth.
    """
    if isinstance(case_dir_or_case, io.Case):
        case, name = case_dir_or_case, None
    else:
        case, name = io.read_case(case_dir_or_case), str(case_dir_or_case)
    if case.truth is None:
        raise ValueError(f"case {name or ''} has no truth tables to score against".strip())
    methods = list(methods)
    if not methods:
        raise ValueError(f"no methods to compare; available: {', '.join(METHODS)}")
    params = method_params(methods, window_s, options)
    for m in methods:
        tracker(m, **params[m])  # a bad option fails here, before any process is started

    rows, results = [], {}
    spawn = mp.get_context("spawn")
    for m in methods:
        with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
            result, timings, base, peak = pool.submit(_fit, m, params[m], case).result()
        scores = metrics.evaluate(
            result, case.truth, sensors=case.sensors, detections=case.detections
        )
        results[m] = result
        rows.append(
            {
                "method": m,
                **{c: getattr(scores, c) for c in COLUMNS[1:10]},
                "build_s": timings["build"],
                "solve_s": timings["solve"],
                "total_s": timings["total"],
                "peak_mib": peak,
                "base_mib": base,
            }
        )
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    if out is not None:
        _write(Path(out), table, results, case, name, params)
    return table


def to_json(table: pd.DataFrame) -> list[dict]:
    """The table's rows as JSON-safe dicts (``None`` for NaN)."""
    rows = []
    for row in table.to_dict(orient="records"):
        rows.append(
            {
                k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in row.items()
            }
        )
    return rows


def to_text(table: pd.DataFrame) -> str:
    """The table as aligned text with its units, shares to 4 decimals, times to 2."""
    shown = table.rename(
        columns={
            "speed_mae_mps": "speed_mae (m/s)",
            "build_s": "build (s)",
            "solve_s": "solve (s)",
            "total_s": "total (s)",
            "peak_mib": "peak (MiB)",
            "base_mib": "base (MiB)",
        }
    )
    formats = {c: "{:.4f}".format for c in ("idf1", "idp", "idr", "track_accuracy")}
    formats["speed_mae (m/s)"] = "{:.3f}".format
    formats |= {c: "{:.2f}".format for c in ("build (s)", "solve (s)", "total (s)")}
    formats |= {c: "{:.0f}".format for c in ("peak (MiB)", "base (MiB)")}
    return shown.to_string(index=False, formatters=formats, na_rep="n/a")


def _write(out: Path, table, results, case: io.Case, name, params) -> None:
    document = {
        "case": name,
        "params": params,
        "memory": "MiB, a fresh process per method: base_mib its resident set before the "
        "fit, peak_mib its resident-set high-water mark during the fit",
        "rows": to_json(table),
    }
    tables = {out / "compare.csv": table, out / "compare.json": json.dumps(document, indent=2)}
    for m, result in results.items():
        tables |= io.result_tables(out / m, result)
    io.write_tables(tables)
    try:
        from flowtrack import plot

        plot._pyplot()
    except ImportError:
        warnings.warn("pictures need matplotlib: pip install 'flowtrack[plot]'", stacklevel=3)
        return
    for m, result in results.items():
        figure = plot.result_time_space(
            result,
            case.detections,
            case.sensors,
            title=f"{m}: {len(result.tracks)} tracks over {len(case.detections)} detections "
            "(dots); colour = speed",
        )
        plot.save_figure(out / f"time_space_{m}.png", figure)
    if case.truth.trajectories is not None:
        figure = plot.error_view(results, case.truth, case.detections, case.sensors)
        plot.save_figure(out / "error_view.png", figure)
