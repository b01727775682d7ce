"""The windowed flow tracker at the paper's road-test scale: end to end, scaling, grid shift.

Three experiments, each run in its own process so that its peak memory is its own (the worker
of ``--jobs 2`` is counted: the peak of this process plus the worker's):

- ``hour``: the paper's road (1.64 km, two lanes, sensors every 15 m on three lines = 330
  sensors) for one hour at the simulator's capacity (demand 2,000 veh/h/lane; the entrance
  lets about 1,850 through), read from CSV, tracked with ``WindowedFlowTracker`` (60 s windows,
  20 s overlap), written as the contract's CSV result: read / features / windows (build and
  solve, summed over windows) / result tables / write, per-window statistics, peak memory,
  CPU time (every thread, and the worker of ``--jobs 2``), and, after the timing, IDF1 and
  track accuracy against the case's truth (detection level);
  the defaults, one clock offset per sensor (``one-offset``), one pass without calibration
  (``one-pass``, ``flowtrack solve --sweeps 1``), the defaults without tail exchanges
  (``no-exchanges``) and without following the vehicle ahead (``no-follow``) and without
  the sensors' strength gains (``no-gains``), without favouring the previous sweep's links
  (``no-keep``), with the sensors calibrated once, from the clock sweep's tracks
  (``calibrate-once``), the clock sweep and one more
  (``two-sweeps``); the defaults, ``two-sweeps`` and ``one-pass`` with every ``--jobs``,
  the others with one; or those of ``--variants``; and the KM
  baseline (``solve.tracker("km")``) end to end on the same case.
  ``--big`` adds a 4,600 s case of about 1.0 M detections.
- ``scaling``: the first T seconds of the big case, T chosen for 1e3 … 1e6 detections;
  tracking time (features + windows) against detections, and its log-log slope.
- ``shift``: a medium ``stopgo`` case (10 min, 1.64 km): the grid moved by half a window;
  the share of detections assigned differently (:func:`flowtrack.windows.assignment_changes`)
  between the two grids and against one window over everything.
- ``shift-small`` (only when asked for): the same on the small case of
  ``tests/test_windows.py`` (5 min of ``stopgo`` on 400 m) for simulator seeds 1–5 (the
  test's is 3; ``--seeds``), following off and at ``costs.FOLLOW_SPEED_MPS`` (the default);
  simulated in memory. ``--p-break`` and ``--keep-nats`` set those :class:`LinkModel` fields
  for both shifts, ``--follow-speed`` for ``shift``.

Cases are simulated into ``--data`` (default /tmp/flowtrack-windows) when absent, never into
the repository. Prints tables and writes ``benchmarks/results/bench_windows.json``.
Measures, never asserts.

Usage::

    PYTHONPATH=src nice python benchmarks/bench_windows.py            # all (~15 min)
    PYTHONPATH=src nice python benchmarks/bench_windows.py --only hour --jobs 1 2
    PYTHONPATH=src nice python benchmarks/bench_windows.py --only shift --p-break 1e-4 \
        -o benchmarks/results/bench_windows_shift_break.json
    PYTHONPATH=src nice python benchmarks/bench_windows.py --only shift --follow-speed 0 \
        -o benchmarks/results/bench_windows_shift_no_follow.json
    PYTHONPATH=src nice python benchmarks/bench_windows.py --only shift-small \
        -o benchmarks/results/bench_windows_shift_small.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import RESULTS_DIR, command, machine, peak_rss_mib, write_json

ROAD = {"length_m": 1640.0, "n_lanes": 2}
CASES = {
    "paper-1h": {"scenario": "free", "duration_s": 3600.0, "demand": 2000.0},
    "paper-1m": {"scenario": "free", "duration_s": 4600.0, "demand": 2000.0},
    "stopgo-10min": {"scenario": "stopgo", "duration_s": 600.0, "demand": None},
}
SIZES = (1e3, 1e4, 1e5, 1e6)


def ensure_case(data: Path, name: str) -> Path:
    """The case folder, simulated (seed 0) and written when absent."""
    folder = data / name
    if (folder / "detections.csv").exists():
        return folder
    from flowtrack.simulate import simulate

    spec = CASES[name]
    traffic = {"demand_veh_h_lane": spec["demand"]} if spec["demand"] else {}
    sim = simulate(
        scenario=spec["scenario"],
        duration_s=spec["duration_s"],
        road=ROAD,
        traffic=traffic,
        seed=0,
    )
    sim.write(folder)
    return folder


def _peak_mib() -> float:
    """This process's peak resident memory plus its largest worker's, MiB."""
    worker = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return peak_rss_mib() + worker / 1024.0


def _cpu_s() -> float:
    """CPU time (user + system, s) of this process's threads and its ended workers so far:
    above the wall time where a library's threads work or spin beside the main one."""
    return sum(
        usage.ru_utime + usage.ru_stime
        for usage in map(resource.getrusage, (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    )


def run_km(folder: str, out: str) -> dict:
    """The KM baseline end to end on the same case: read, track, write (s)."""
    from flowtrack import io, solve

    start, cpu = time.perf_counter(), _cpu_s()
    sensors = io.read_sensors(Path(folder) / "sensors.csv")
    detections = io.read_detections(Path(folder) / "detections.csv", sensors)
    read = time.perf_counter()
    tracker = solve.tracker("km").fit(detections, sensors)
    fitted = time.perf_counter()
    io.write_result(out, tracker.result_)
    written = time.perf_counter()
    peak = _peak_mib()
    return {
        "case": Path(folder).name,
        "method": "km",
        "detections": len(detections),
        "read_s": read - start,
        "fit_s": fitted - read,
        "write_s": written - fitted,
        "total_s": written - start,
        "cpu_s": _cpu_s() - cpu,
        "peak_rss_mib": peak,
        **_identity_scores(folder, tracker.result_, sensors, detections),
    }


VARIANTS = {
    "default": {},
    # One clock offset per sensor over the whole hour (no moving offsets).
    "one-offset": {"clock_memory": None},
    # The windows and the min-cost flow alone: no re-weighting passes, no clock calibration.
    "one-pass": {"n_passes": 1, "calibrate_clocks": False},
    # The defaults without the tail exchanges after the last pass (flowtrack.exchanges).
    "no-exchanges": {"exchanges": False},
    # Slow vehicles not predicted from their leaders' tracks (flowtrack solve --no-follow).
    "no-follow": {"model": {"follow_speed_mps": 0.0}},
    # No strength gains calibrated (flowtrack solve --no-gains).
    "no-gains": {"calibrate_gains": False},
    # Sweeps that do not favour the previous sweep's links (LinkModel.keep_nats 0).
    "no-keep": {"model": {"keep_nats": 0.0}},
    # The clocks and gains estimated once, from the clock sweep (recalibrate=False).
    "calibrate-once": {"recalibrate": False},
    # The clock sweep and one sweep costed from its tracks (flowtrack solve --sweeps 2).
    "two-sweeps": {"n_passes": 2},
}
"""``WindowedFlowTracker`` settings of the ``hour`` variants; a ``model`` dict is the
:class:`LinkModel` defaults with those values."""

EVERY_JOBS = ("default", "two-sweeps", "one-pass")
"""The variants run with every ``--jobs``; the others with one job."""


def run_end_to_end(folder: str, jobs: int, out: str, variant: str = "default") -> dict:
    """Read, track, write; per-stage wall times (s) and peak memory (MiB)."""
    from flowtrack import io
    from flowtrack.costs import LinkModel
    from flowtrack.windows import WindowedFlowTracker

    start, cpu = time.perf_counter(), _cpu_s()
    sensors = io.read_sensors(Path(folder) / "sensors.csv")
    detections = io.read_detections(Path(folder) / "detections.csv", sensors)
    read = time.perf_counter()
    settings = dict(VARIANTS[variant])
    if "model" in settings:
        settings["model"] = LinkModel(**settings["model"])
    tracker = WindowedFlowTracker(n_jobs=jobs, **settings).fit(detections, sensors)
    fitted = time.perf_counter()
    io.write_result(out, tracker.result_)
    written = time.perf_counter()
    w = tracker.windows_
    solved = w[w["free"] > 0]
    peak = _peak_mib()
    return {
        "case": Path(folder).name,
        "variant": variant,
        "jobs": jobs,
        "detections": len(detections),
        "windows": len(w),
        "read_s": read - start,
        **{f"{k}_s": v for k, v in tracker.timings_.items() if k != "total"},
        "write_s": written - fitted,
        "total_s": written - start,
        "cpu_s": _cpu_s() - cpu,
        "window_build_s": _stats(solved["build_s"]),
        "window_solve_s": _stats(solved["solve_s"]),
        "window_free": _stats(solved["free"]),
        "window_edges": _stats(solved["edges"]),
        "mean_passes": float(solved["passes"].mean()),
        "windows_by_worker": int(w["process"].sum()),
        "tracks": tracker.n_tracks_,
        "peak_rss_mib": peak,
        **_identity_scores(folder, tracker.result_, sensors, detections),
    }


def _identity_scores(folder, result, sensors, detections) -> dict:
    """IDF1 and track accuracy against the case's truth (detection level; the
    position-level metrics would take longer than the tracking), after the timing."""
    from flowtrack import io, metrics

    truth = io.read_truth(folder)
    truth = io.Truth(truth.detections, truth.vehicles, None)
    scores = metrics.evaluate(result, truth, sensors=sensors, detections=detections)
    return {"idf1": scores.idf1, "track_accuracy": scores.track_accuracy}


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {}
    return {
        "mean": float(v.mean()),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
        "sum": float(v.sum()),
    }


def run_scaling(folder: str, size: float) -> dict:
    """Track the first detections of the case up to about ``size`` of them."""
    from flowtrack import io
    from flowtrack.windows import WindowedFlowTracker

    sensors = io.read_sensors(Path(folder) / "sensors.csv")
    detections = io.read_detections(Path(folder) / "detections.csv", sensors)
    detections = detections.sort_values("t_on", kind="stable").iloc[: int(size)]
    tracker = WindowedFlowTracker().fit(detections, sensors)
    t = tracker.timings_
    return {
        "detections": len(detections),
        "span_s": float(detections["t_on"].max() - detections["t_on"].min()),
        "windows": len(tracker.windows_),
        "track_s": t["features"] + t["windows"],
        "build_s": t["build"],
        "solve_s": t["solve"],
        "peak_rss_mib": _peak_mib(),
    }


def two_grids(detections, sensors, **settings):
    """``WindowedFlowTracker(**settings)`` fitted on the default grid and on the grid moved
    by half a window: (base, shifted)."""
    from flowtrack.windows import WINDOW_S, WindowedFlowTracker

    origin = float(detections["t_on"].min()) + settings.get("window_s", WINDOW_S) / 2
    base = WindowedFlowTracker(**settings).fit(detections, sensors)
    shifted = WindowedFlowTracker(origin_s=origin, **settings).fit(detections, sensors)
    return base, shifted


def run_shift(folder: str, n_passes: int, overrides: dict) -> dict:
    """Two grids half a window apart, and one window over everything, with the
    :class:`LinkModel` defaults but for ``overrides`` (field: value)."""
    from flowtrack import io
    from flowtrack.costs import LinkModel
    from flowtrack.windows import WindowedFlowTracker, assignment_changes

    sensors = io.read_sensors(Path(folder) / "sensors.csv")
    detections = io.read_detections(Path(folder) / "detections.csv", sensors)
    t = detections["t_on"].to_numpy()
    model = replace(LinkModel(), **overrides)
    base, shifted = two_grids(detections, sensors, model=model, n_passes=n_passes)
    whole = WindowedFlowTracker(model=model, n_passes=n_passes, window_s=1e7)
    whole.fit(detections, sensors)

    def changed(a, b):
        return assignment_changes(a.labels_, b.labels_, t, a.satellite_, b.satellite_)

    return {
        "case": Path(folder).name,
        "n_passes": n_passes,
        "p_break": model.p_break,
        "follow_speed_mps": model.follow_speed_mps,
        "keep_nats": model.keep_nats,
        "detections": len(detections),
        "windows": len(base.windows_),
        "shift_changed": changed(base, shifted),
        "base_vs_global": changed(base, whole),
        "shifted_vs_global": changed(shifted, whole),
        "windowed_s": base.timings_["features"] + base.timings_["windows"],
        "global_s": whole.timings_["features"] + whole.timings_["windows"],
    }


def _child(kind: str, *args) -> dict:
    cmd = [sys.executable, __file__, "--one", kind, *map(str, args)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{kind} {args} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


SMALL_SEEDS = (1, 2, 3, 4, 5)
"""Simulator seeds of the ``shift-small`` case (``tests/test_windows.py`` uses 3)."""


def small_shifts(seed: int, overrides: dict) -> list[dict]:
    """The grid shift (default sweeps) on the test's small ``stopgo`` case of ``seed``,
    following off and on, with the :class:`LinkModel` defaults but for ``overrides``."""
    from flowtrack.costs import FOLLOW_SPEED_MPS, LinkModel
    from flowtrack.simulate import simulate
    from flowtrack.windows import assignment_changes

    sim = simulate(scenario="stopgo", duration_s=300.0, road={"length_m": 400.0}, seed=seed)
    detections, sensors = sim.detections, sim.sensors
    t = detections["t_on"].to_numpy()
    rows = []
    for follow in (0.0, FOLLOW_SPEED_MPS):
        model = replace(LinkModel(), **{**overrides, "follow_speed_mps": follow})
        base, shifted = two_grids(detections, sensors, model=model)
        changed = assignment_changes(
            base.labels_, shifted.labels_, t, base.satellite_, shifted.satellite_
        )
        rows.append(
            {
                "seed": seed,
                "detections": len(t),
                "p_break": model.p_break,
                "keep_nats": model.keep_nats,
                "follow_speed_mps": follow,
                "shift": changed,
            }
        )
        print(
            f"small stopgo seed {seed} ({len(t)} det), follow {follow:g} m/s: "
            f"{100 * changed:.3f} % changed",
            flush=True,
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/flowtrack-windows"))
    parser.add_argument("--only", nargs="*", default=["hour", "scaling", "shift"])
    parser.add_argument("--jobs", type=int, nargs="*", default=[1, 2])
    parser.add_argument(
        "--variants",
        nargs="*",
        choices=list(VARIANTS),
        default=list(VARIANTS),
        help=f"hour: the variants to run, of {list(VARIANTS)} (default: all); "
        f"{' and '.join(EVERY_JOBS)} with every --jobs, the others with one job",
    )
    parser.add_argument("--big", action="store_true", help="also the 1.0 M-detection case")
    parser.add_argument("--repeat", type=int, default=2, help="end-to-end runs per setting")
    parser.add_argument(
        "--p-break",
        type=float,
        help="shift and shift-small with this break prior (LinkModel.p_break)",
    )
    parser.add_argument(
        "--follow-speed",
        type=float,
        help="the grid shift with this LinkModel.follow_speed_mps (m/s; following its leader)",
    )
    parser.add_argument(
        "--keep-nats",
        type=float,
        help="shift and shift-small with this LinkModel.keep_nats (nats; 0: sweeps keep nothing)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="*",
        default=list(SMALL_SEEDS),
        help=f"shift-small: the simulator seeds (default {' '.join(map(str, SMALL_SEEDS))})",
    )
    parser.add_argument("--one", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("-o", "--output", type=Path, default=RESULTS_DIR / "bench_windows.json")
    args = parser.parse_args(argv)
    if args.one:
        kind, *rest = args.one
        if kind == "hour":
            row = run_end_to_end(rest[0], int(rest[1]), rest[2], rest[3])
        elif kind == "km":
            row = run_km(rest[0], rest[1])
        elif kind == "scaling":
            row = run_scaling(rest[0], float(rest[1]))
        else:
            row = run_shift(rest[0], int(rest[1]), json.loads(rest[2]))
        print(json.dumps(row))
        return 0

    # The LinkModel fields the shift options set (--follow-speed: the 10-min case only).
    overrides = {
        name: value
        for name, value in (("p_break", args.p_break), ("keep_nats", args.keep_nats))
        if value is not None
    }
    payload: dict = {
        "benchmark": "bench_windows",
        "command": command("bench_windows.py", argv),
        "machine": machine(),
    }
    if "hour" in args.only:
        rows = []
        names = ["paper-1h", "paper-1m"] if args.big else ["paper-1h"]
        for name in names:
            folder = ensure_case(args.data, name)
            settings = [
                (variant, jobs)
                for variant in args.variants
                for jobs in (args.jobs if variant in EVERY_JOBS else [1])
            ]
            for variant, jobs in settings:
                for _ in range(args.repeat):
                    out = args.data / f"result-{name}-{variant}-{jobs}"
                    row = _child("hour", folder, jobs, out, variant)
                    row["load_average_1"] = os.getloadavg()[0]
                    rows.append(row)
                    print(
                        f"{name:>9} {variant:>8} jobs {jobs}: {row['detections']:>8} det  read "
                        f"{row['read_s']:5.2f}  features {row['features_s']:5.2f}  windows "
                        f"{row['windows_s']:6.2f} (build {row['build_s']:6.2f} solve "
                        f"{row['solve_s']:6.2f})  result {row['result_s']:5.2f}  write "
                        f"{row['write_s']:5.2f}  total {row['total_s']:6.2f} s (CPU "
                        f"{row['cpu_s']:6.2f} s)  peak "
                        f"{row['peak_rss_mib']:6.0f} MiB  IDF1 {row['idf1']:.4f}",
                        flush=True,
                    )
        payload["end_to_end"] = rows
        km = []
        for name in names:
            folder = ensure_case(args.data, name)
            row = _child("km", folder, args.data / f"result-{name}-km")
            row["load_average_1"] = os.getloadavg()[0]
            km.append(row)
            print(
                f"{name:>9} km: {row['detections']:>8} det  read {row['read_s']:5.2f}  fit "
                f"{row['fit_s']:6.2f}  write {row['write_s']:5.2f}  total {row['total_s']:6.2f} s"
                f" (CPU {row['cpu_s']:6.2f} s)  peak {row['peak_rss_mib']:6.0f} MiB  IDF1 "
                f"{row['idf1']:.4f}",
                flush=True,
            )
        payload["km_end_to_end"] = km
    if "scaling" in args.only:
        folder = ensure_case(args.data, "paper-1m")
        rows = [_child("scaling", folder, size) for size in SIZES]
        for row in rows:
            print(
                f"scaling {row['detections']:>8} det ({row['span_s']:7.1f} s, "
                f"{row['windows']:3d} windows): track {row['track_s']:7.2f} s  build "
                f"{row['build_s']:6.2f}  solve {row['solve_s']:6.2f}  peak "
                f"{row['peak_rss_mib']:6.0f} MiB",
                flush=True,
            )
        n = np.array([r["detections"] for r in rows], dtype=float)
        fit = n >= 1e4
        slope = {
            k: float(
                np.polyfit(
                    np.log(n[fit]), np.log([r[k] for r in rows if r["detections"] >= 1e4]), 1
                )[0]
            )
            for k in ("track_s", "build_s", "solve_s")
        }
        print(f"log-log slope (>= 1e4 detections): {slope}")
        payload["scaling"] = {"rows": rows, "slope_from_1e4": slope}
    if "shift" in args.only:
        rows = []
        for n_passes in (1, 3):
            model = dict(overrides)
            if args.follow_speed is not None:
                model["follow_speed_mps"] = args.follow_speed
            case = ensure_case(args.data, "stopgo-10min")
            row = _child("shift", case, n_passes, json.dumps(model))
            rows.append(row)
            print(
                f"grid shift on {row['case']} ({row['detections']} det, {row['windows']} "
                f"windows, {n_passes} passes): {100 * row['shift_changed']:.3f} % changed; "
                f"vs one window over all: {100 * row['base_vs_global']:.3f} % / "
                f"{100 * row['shifted_vs_global']:.3f} %",
                flush=True,
            )
        payload["shift"] = rows
    if "shift-small" in args.only:
        payload["shift_small"] = [
            row for seed in args.seeds for row in small_shifts(seed, overrides)
        ]
    write_json(args.output, payload)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
