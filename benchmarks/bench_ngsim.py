"""Real stop-and-go traffic: flow against KM on the NGSIM I-80 trajectories of Coifman & Li
(2017) driving the simulator's sensor model.

Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_ngsim.py            # ~6 min
    PYTHONPATH=src nice python benchmarks/bench_ngsim.py --cases 15m,8m --seeds 1

The data are not in the repository: ``../shared/data/ngsim-i80-coifman-li-2017/`` beside it
(``$FLOWTRACK_SHARED`` names another ``shared`` folder); without them the script says so and
exits 0. The recording, six lanes (lane changes included) over 1,003 s, goes through
``flowtrack simulate --trajectories`` (:mod:`flowtrack.external`: rear bumpers, assumed
lengths with ~3 % heavy vehicles, 3.7 m lanes): sensors on the seven lane lines every 15 m
(default) or 8 m over the 68 m (385–453 m) at whose ends nine in ten of its vehicles are
recorded (``SimulationConfig.trajectories_coverage``; the recording spans about 92 m), the default
faults, and a small sweep of them at 15 m (:data:`CASES`). The sensor faults are drawn by
the seed (``--seeds``, default 1,2). Methods from ``--methods`` (default ``flow,km``; names
the solve registry does not know are skipped). Prints every run, the mean per case and
flow's identity errors as a fraction of KM's; writes ``benchmarks/results/bench_ngsim.json``.
Measures, never asserts.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import pandas as pd
from _cases import simulated_case
from _results import RESULTS_DIR, command, machine, write_json
from _scoring import known_methods, score_case, summarise

SHARED = Path(os.environ.get("FLOWTRACK_SHARED", Path(__file__).resolve().parents[2] / "shared"))
"""The shared data folder beside the repository (``$FLOWTRACK_SHARED`` overrides it)."""

NGSIM_FILE = SHARED / "data/ngsim-i80-coifman-li-2017/trajectories.csv.gz"

LANE_WIDTH_M = 3.7
"""I-80's 12 ft lanes, m."""

CASES = {
    "15m": {},
    "8m": {"layout": {"spacing_m": 8.0}},
    "15m miss 5%": {"sensing": {"miss_rate": 0.05}},
    "15m miss 10%": {"sensing": {"miss_rate": 0.10}},
    "15m clock 50ms": {"sensing": {"clock_sd_s": 0.05}},
    "15m clock 200ms": {"sensing": {"clock_sd_s": 0.2}},
    "15m false 10/h": {"sensing": {"false_rate_per_h": 10.0}},
}
"""Case name → simulator settings on top of the default faults and 15 m spacing."""


def ngsim_case(name: str, seed: int, duration_s: float | None = None) -> Path:
    """The simulated detections of the NGSIM trajectories for case ``name`` (cached)."""
    settings = {
        "trajectories": str(NGSIM_FILE),
        "road": {"lane_width_m": LANE_WIDTH_M},
        "seed": seed,
        **CASES[name],
    }
    if duration_s:
        settings["duration_s"] = duration_s
    span = f"-{duration_s:g}s" if duration_s else ""
    return simulated_case(f"ngsim-{name.replace(' ', '_')}{span}-seed{seed}", **settings)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--methods", default="flow,km", help="comma-separated method names")
    parser.add_argument("--seeds", default="1,2", help="comma-separated seeds of the faults")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma list of {list(CASES)}")
    parser.add_argument(
        "--duration", type=float, default=None, help="first seconds only (default: all 1,003 s)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_ngsim.json")
    args = parser.parse_args(argv)
    if not NGSIM_FILE.exists():
        print(f"skipped: NGSIM data not found at {NGSIM_FILE} (set FLOWTRACK_SHARED)")
        return 0
    methods = known_methods(args.methods)
    seeds = [int(s) for s in args.seeds.split(",")]

    rows = []
    for name in args.cases.split(","):
        for seed in seeds:
            folder = ngsim_case(name, seed, args.duration)
            for method in methods:
                rows.append({"case": name, "seed": seed, **score_case(folder, method)})
                print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    summary = summarise(pd.DataFrame(rows), ["case"])
    payload = {
        "benchmark": "bench_ngsim: flow vs KM on NGSIM I-80 (Coifman & Li 2017) through the "
        "sensor model",
        "command": command("bench_ngsim.py", argv),
        "machine": machine(),
        "data": "ngsim-i80-coifman-li-2017/trajectories.csv.gz (../shared)",
        "duration_s": args.duration,
        "seeds": seeds,
        "cases": {name: CASES[name] for name in args.cases.split(",")},
        **summary,
        "runs": rows,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
