"""The multi-commodity LP on a 2-minute stop-and-go slice, against the flow and KM methods.

Run from the repository root (niced: the machine is shared)::

    PYTHONPATH=src nice /work/venv/bin/python benchmarks/bench_lp.py
    PYTHONPATH=src nice /work/venv/bin/python benchmarks/bench_lp.py --methods lp-highs,flow

Case: ``flowtrack.simulate`` scenario ``stopgo`` on the paper's road (1.64 km, two lanes,
sensors every 15 m on three lines; ``PAPER_ROAD``), 240 s, seed 0 (``--seed``), cached under
``$FLOWTRACK_BENCH_CACHE`` or /tmp/flowtrack-bench (never in the repository). The slice is
the detections with ``t_on`` in [60, 180) s: the first closure of lane 0 (60–120 s), the jam
it starts and its discharge. Truth is restricted to the slice's detections and scored at the
detection level (:func:`flowtrack.metrics.evaluate` without trajectories: the truth's
positions outside the slice would count as misses).

Methods, each in its own process (its peak resident memory is its own):

- ``lp-highs``, ``lp-clarabel``: :class:`flowtrack.multicommodity.MultiCommodityTracker`
  (Clarabel is given ``--clarabel-timeout`` seconds and recorded as timed out past it);
- ``flow``: the ``flow`` method (:class:`flowtrack.windows.WindowedFlowTracker`, 60 s
  windows, 20 s overlap);
- ``flow-1w``: :class:`flowtrack.flow.FlowTracker` on the whole slice as one window (the
  LP's own first solve);
- ``km``: the KM baseline (:class:`flowtrack.km.KMTracker`, CV).

Prints a table and writes ``benchmarks/results/bench_lp.json`` (``bench_lp_seed1.json`` for
``--seed 1``). It asserts nothing.

``--scaling`` instead runs ``lp-highs`` alone on slices of 1 to 4 minutes of the same case
(:data:`SCALING_SLICES`) for the module's size limits, and writes
``benchmarks/results/bench_lp_scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _cases import PAPER_ROAD, simulated_case
from _results import RESULTS_DIR, command, machine, peak_rss_mib, write_json

CASE = {"scenario": "stopgo", "duration_s": 240.0}
SLICE_S = (60.0, 180.0)
SCALING_SLICES = ((60.0, 120.0), (60.0, 180.0), (60.0, 240.0), (0.0, 240.0))
METHODS = ("lp-highs", "lp-clarabel", "flow", "flow-1w", "km")
SCORES = ("idf1", "track_accuracy", "id_switches", "fragmentations", "false_tracks", "count_error")


def load_slice(folder: Path, slice_s=SLICE_S):
    """(sensors, detections, truth) of the detections with ``t_on`` in ``slice_s`` (s)."""
    from flowtrack import io

    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    t = detections["t_on"]
    detections = detections[(t >= slice_s[0]) & (t < slice_s[1])].reset_index(drop=True)
    truth = io.read_truth(folder)
    kept = truth.detections[truth.detections["det_id"].isin(detections["det_id"])]
    seen = truth.vehicles["vehicle_id"].isin(kept["vehicle_id"])
    truth = io.Truth(kept.reset_index(drop=True), truth.vehicles[seen].reset_index(drop=True), None)
    return sensors, detections, truth


def run_one(folder: str, method: str, slice_s=SLICE_S) -> dict:
    """Track the slice with one method (in this process) and score it; the row of the table."""
    from flowtrack import metrics, solve

    sensors, detections, truth = load_slice(Path(folder), slice_s)
    start = time.perf_counter()
    if method.startswith("lp-"):
        tracker = solve.tracker("lp", solver=method[3:])
    elif method == "flow-1w":
        from flowtrack.flow import FlowTracker

        tracker = FlowTracker()
    else:
        tracker = solve.tracker(method)
    tracker.fit(detections, sensors)
    seconds = time.perf_counter() - start
    if method == "flow-1w":
        from flowtrack.layout import Layout
        from flowtrack.tracks import build_result

        n_lanes = Layout.from_frame(sensors).n_lanes
        result = build_result(
            detections, tracker.features_, tracker.labels_, n_lanes, satellite=tracker.satellite_
        )
        timings = {"build": tracker.build_time_s_, "solve": tracker.solve_time_s_}
    else:
        result, timings = tracker.result_, tracker.timings_
    scores = metrics.evaluate(result, truth, sensors=sensors, detections=detections).to_dict()
    row = {
        "method": method,
        "slice_s": list(slice_s),
        "detections": len(detections),
        "seconds": seconds,
        **{f"{k}_s": v for k, v in timings.items()},
        **{k: scores[k] for k in SCORES},
        "tracks": int(scores["n_tracks"]),
        "vehicles": int(scores["n_vehicles"]),
        "peak_rss_mib": peak_rss_mib(),
    }
    if method.startswith("lp-"):
        row.update(
            lp_bound=tracker.lp_bound_,
            objective=tracker.objective_,
            gap=tracker.gap_,
            fractional_edges=tracker.fractional_["edges"],
            fractional_share=tracker.fractional_["share"],
            fractional_commodities=tracker.fractional_["commodities"],
            **tracker.commodities_,
            seconds_per_detection=timings["solve"] / max(len(detections), 1),
        )
    return row


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods")
    parser.add_argument(
        "--clarabel-timeout", type=float, default=1800.0, help="seconds given to lp-clarabel"
    )
    parser.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    parser.add_argument("--scaling", action="store_true", help="lp-highs on 1-4 min slices")
    parser.add_argument("--out", type=Path, help="result JSON (default by mode)")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        folder, method, start, end = args.child
        print(json.dumps(run_one(folder, method, (float(start), float(end)))))
        return 0

    folder = simulated_case(f"stopgo-240s-seed{args.seed}", **CASE, seed=args.seed, **PAPER_ROAD)
    suffix = f"_seed{args.seed}" if args.seed else ""
    if args.scaling:
        out = args.out or RESULTS_DIR / f"bench_lp_scaling{suffix}.json"
        return scaling(folder, out, args.seed, command("bench_lp.py", argv))
    rows = []
    for method in args.methods.split(","):
        timeout = args.clarabel_timeout if method == "lp-clarabel" else None
        try:
            child = subprocess.run(
                [sys.executable, __file__, "--child", str(folder), method, *map(str, SLICE_S)],
                check=True,
                capture_output=True,
                text=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired:
            rows.append({"method": method, "timed_out_s": timeout})
            print(f"{method}: timed out after {timeout:.0f} s", flush=True)
            continue
        rows.append(json.loads(child.stdout.strip().splitlines()[-1]))
        print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    header = (
        "method",
        "total s",
        "build s",
        "solve s",
        "LP bound",
        "rounded",
        "gap",
        "frac %",
        "RSS MiB",
        "IDF1",
        "track acc",
        "ID sw",
        "frag",
    )
    print("".join(f"{h:>12}" for h in header))
    for row in rows:
        cells = (
            row["method"],
            _fmt(row.get("seconds"), ".1f"),
            _fmt(row.get("build_s"), ".1f"),
            _fmt(row.get("solve_s"), ".1f"),
            _fmt(row.get("lp_bound"), ".1f"),
            _fmt(row.get("objective"), ".1f"),
            _fmt(row.get("gap"), ".1e"),
            _fmt(None if "fractional_share" not in row else 100 * row["fractional_share"], ".2f"),
            _fmt(row.get("peak_rss_mib"), ".0f"),
            _fmt(row.get("idf1"), ".4f"),
            _fmt(row.get("track_accuracy"), ".4f"),
            _fmt(row.get("id_switches"), "d"),
            _fmt(row.get("fragmentations"), "d"),
        )
        print("".join(f"{c:>12}" for c in cells))
    payload = {
        "benchmark": "multi-commodity LP on a 2-minute stopgo slice vs the flow and KM methods",
        "command": command("bench_lp.py", argv),
        "machine": machine(),
        "case": {**CASE, "seed": args.seed, **PAPER_ROAD, "slice_s": list(SLICE_S)},
        "rows": rows,
    }
    out = args.out or RESULTS_DIR / f"bench_lp{suffix}.json"
    write_json(out, payload)
    print(f"wrote {out}")
    return 0


def scaling(folder: Path, out: Path, seed: int, run_command: str) -> int:
    """``lp-highs`` on each of :data:`SCALING_SLICES`, one process each; table and JSON
    (``run_command``: the command line recorded in it)."""
    rows = []
    for start, end in SCALING_SLICES:
        child = subprocess.run(
            [sys.executable, __file__, "--child", str(folder), "lp-highs", str(start), str(end)],
            check=True,
            capture_output=True,
            text=True,
        )
        rows.append(json.loads(child.stdout.strip().splitlines()[-1]))
        print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)
    header = ("slice s", "detections", "variables", "build s", "solve s", "ms/det", "RSS MiB")
    print("".join(f"{h:>12}" for h in header))
    for row in rows:
        cells = (
            "{:g}-{:g}".format(*row["slice_s"]),
            f"{row['detections']:,}",
            f"{row['variables']:,}",
            f"{row['build_s']:.1f}",
            f"{row['solve_s']:.1f}",
            f"{1000 * row['seconds_per_detection']:.2f}",
            f"{row['peak_rss_mib']:.0f}",
        )
        print("".join(f"{c:>12}" for c in cells))
    payload = {
        "benchmark": "multi-commodity LP (HiGHS) size scaling on stopgo slices",
        "command": run_command,
        "machine": machine(),
        "case": {**CASE, "seed": seed, **PAPER_ROAD},
        "rows": rows,
    }
    write_json(out, payload)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
