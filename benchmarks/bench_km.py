"""Speed and memory of the KM baseline on a simulated hour of the paper's road.

Run from the repository root (one benchmark at a time, niced: the machine is shared)::

    PYTHONPATH=src nice /work/venv/bin/python benchmarks/bench_km.py

Cases (simulated with ``flowtrack.simulate`` on the paper's 1.64 km two-lane road, sensors
every 15 m on three lines, seed 0, cached under ``$FLOWTRACK_BENCH_CACHE`` or
/tmp/flowtrack-bench, never in the repository):

- ``paper-1h``: one hour of ``free`` traffic at 1,500 veh/h/lane;
- ``paper-1h-dense``: one hour of ``dense`` traffic at 1,900 veh/h/lane (near capacity);
- ``paper-90min``: 90 minutes of ``free`` traffic, about a million detections.

Each (case, motion model) runs in its own process, so that its peak resident memory
(``_results.peak_rss_mib``) is its own; the time of :meth:`flowtrack.km.KMTracker.fit` is
split into its stages (``timings_``); reading the CSV files is timed apart. Prints a table
and writes ``benchmarks/results/bench_km.json``. It measures and asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _cases import PAPER_ROAD, simulated_case
from _results import RESULTS_DIR, machine, peak_rss_mib, write_json

CASES = {
    "paper-1h": {"scenario": "free", "duration_s": 3600.0},
    "paper-1h-dense": {"scenario": "dense", "duration_s": 3600.0},
    "paper-90min": {"scenario": "free", "duration_s": 5400.0},
}


def run_one(folder: str, motion: str) -> dict:
    """Read one case and track it (in this process); the row of the table."""
    from flowtrack import io, tracks
    from flowtrack.km import KMTracker

    start = time.perf_counter()
    sensors = io.read_sensors(Path(folder) / "sensors.csv")
    detections = io.read_detections(Path(folder) / "detections.csv", sensors)
    read_s = time.perf_counter() - start
    tracker = KMTracker(motion=motion).fit(detections, sensors)
    summary = tracks.summarise(tracker.result_)
    n = len(detections)
    return {
        "motion": motion,
        "sensors": len(sensors),
        "detections": n,
        "read_s": read_s,
        **{f"{k}_s": v for k, v in tracker.timings_.items()},
        "detections_per_s": n / tracker.timings_["total"],
        "vehicles": summary["vehicles"],
        "tracks": summary["tracks"],
        "peak_rss_mib": peak_rss_mib(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    parser.add_argument("--motions", default="cv,ca", help="comma-separated motion models")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_km.json")
    parser.add_argument("--child", nargs=2, metavar=("FOLDER", "MOTION"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(run_one(*args.child)))
        return 0

    rows = []
    for name in args.cases.split(","):
        folder = simulated_case(name, **CASES[name], **PAPER_ROAD, seed=0)
        for motion in args.motions.split(","):
            child = subprocess.run(
                [sys.executable, __file__, "--child", str(folder), motion],
                check=True,
                capture_output=True,
                text=True,
            )
            rows.append({"case": name, **CASES[name], **json.loads(child.stdout)})

    header = ("case", "motion", "detections", "read s", "fit s", "assoc s", "det/s", "RSS MiB")
    print("".join(f"{h:>15}" for h in header))
    for row in rows:
        cells = (
            row["case"],
            row["motion"],
            f"{row['detections']:,}",
            f"{row['read_s']:.1f}",
            f"{row['total_s']:.1f}",
            f"{row['associate_s']:.1f}",
            f"{row['detections_per_s']:,.0f}",
            f"{row['peak_rss_mib']:.0f}",
        )
        print("".join(f"{c:>15}" for c in cells))
    payload = {
        "benchmark": "KM baseline speed and memory, one simulated hour of the paper's road",
        "command": "PYTHONPATH=src nice python benchmarks/bench_km.py",
        "machine": machine(),
        "road": PAPER_ROAD,
        "rows": rows,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
