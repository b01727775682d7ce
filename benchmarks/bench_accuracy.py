"""The headline accuracy table: the global min-cost flow against the paper's one-hop KM
baseline on simulated cases of the paper's road.

Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_accuracy.py            # ~5 min
    PYTHONPATH=src nice python benchmarks/bench_accuracy.py --quick    # smoke: 1 seed, 2 min

Cases: the simulator's ``free``, ``dense`` and ``stopgo`` scenarios on the paper's road
(1.64 km, two lanes, sensors every 15 m on three lines), 5 minutes each, seeds 1–3, default
faults; simulated once into ``$FLOWTRACK_BENCH_CACHE`` (default /tmp/flowtrack-bench). Methods
(``--methods``, default ``flow,km,km-clocks``: ``km-clocks`` is KM given the flow method's
sensor calibration, clocks and gains, ``_scoring.VARIANTS``) with their default options, scored by
:func:`flowtrack.metrics.evaluate`: IDF1, IDP, IDR, track accuracy, ID switches,
fragmentations, false tracks, count error, speed MAE (m/s) and the tracker's wall time (s).
Prints every run, the mean per scenario and flow's identity errors (1 − IDF1) as a fraction
of KM's; writes ``benchmarks/results/bench_accuracy.json`` (``--quick``:
``bench_accuracy_quick.json`` in the case cache, not the repository). Measures, never asserts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from _cases import CACHE, PAPER_ROAD, paper_case
from _results import RESULTS_DIR, command, machine, write_json
from _scoring import COLUMNS, known_methods, print_table, score_case, summarise

SCENARIOS = ("free", "dense", "stopgo")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--methods", default="flow,km,km-clocks", help="comma-separated method names"
    )
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated simulator seeds")
    parser.add_argument("--duration", type=float, default=300.0, help="seconds per case")
    parser.add_argument("--quick", action="store_true", help="one seed, 120 s cases (smoke)")
    parser.add_argument("--out", type=Path, default=None, help="JSON path")
    args = parser.parse_args(argv)
    seeds = [1] if args.quick else [int(s) for s in args.seeds.split(",")]
    duration = 120.0 if args.quick else args.duration
    quick_out = CACHE / "bench_accuracy_quick.json"
    out = args.out or (quick_out if args.quick else RESULTS_DIR / "bench_accuracy.json")
    methods = known_methods(args.methods)

    rows = []
    for scenario in SCENARIOS:
        for seed in seeds:
            folder = paper_case(scenario, seed, duration)
            for method in methods:
                rows.append({"scenario": scenario, "seed": seed, **score_case(folder, method)})
                print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    runs = pd.DataFrame(rows)
    print("\nPer case")
    print_table(runs.set_index(["scenario", "seed", "method"])[COLUMNS])
    summary = summarise(runs, ["scenario"])
    payload = {
        "benchmark": "bench_accuracy: flow vs KM on simulated cases of the paper's road",
        "command": command("bench_accuracy.py", argv),
        "machine": machine(),
        "road": PAPER_ROAD,
        "duration_s": duration,
        "seeds": seeds,
        **summary,
        "runs": rows,
    }
    write_json(out, payload)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
