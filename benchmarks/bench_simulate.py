"""Benchmark of `flowtrack simulate` on the paper's road test (1.64 km, two lanes, sensors every
15 m on the three lane lines ≈ 330 sensors, 1,500 veh/h/lane), 10 minutes and one hour, plus a
medium `stopgo` case that is also written to benchmarks/out/stopgo-medium for other benchmarks.

Each case runs in its own process so its peak memory is its own. Prints a table and
writes benchmarks/results/bench_simulate.json. Measures, never asserts.

    PYTHONPATH=src nice python benchmarks/bench_simulate.py [--cases paper-10min,paper-1h,...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from _results import peak_rss_mib

HERE = Path(__file__).resolve().parent
CASES = {
    "paper-10min": {"scenario": "free", "duration_s": 600.0},
    "paper-1h": {"scenario": "free", "duration_s": 3600.0},
    "stopgo-medium": {"scenario": "stopgo", "duration_s": 600.0, "write": True},
}
ROAD = {"road": {"length_m": 1640.0, "n_lanes": 2}, "traffic": {"demand_veh_h_lane": 1500.0}}


def run_one(name: str) -> dict:
    from flowtrack.simulate import simulate, summary

    spec = dict(CASES[name])
    write = spec.pop("write", False)
    start = time.perf_counter()
    sim = simulate(**spec, **ROAD, seed=0)
    elapsed = time.perf_counter() - start
    out = {
        "case": name,
        **spec,
        "wall_s": round(elapsed, 2),
        **{f"{k}_s": round(v, 2) for k, v in sim.timings_s.items()},
        "sensors": len(sim.sensors),
        "vehicles": len(sim.truth.vehicles),
        "detections": len(sim.detections),
        "truth_trajectory_rows": len(sim.truth.trajectories),
        "share_below_5_mps": summary(sim)["share_below_5_mps"],
    }
    if write:
        start = time.perf_counter()
        sim.write(HERE / "out" / name)
        out["write_s"] = round(time.perf_counter() - start, 2)
        out["written_to"] = str((HERE / "out" / name).relative_to(HERE.parent))
    out["peak_rss_mib"] = round(peak_rss_mib(), 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one)))
        return
    rows = []
    for name in args.cases.split(","):
        proc = subprocess.run(
            [sys.executable, __file__, "--one", name],
            capture_output=True,
            text=True,
            check=True,
            env=os.environ,
        )
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    columns = [
        "case",
        "duration_s",
        "wall_s",
        "traffic_s",
        "sensing_s",
        "truth_s",
        "sensors",
        "vehicles",
        "detections",
        "share_below_5_mps",
        "peak_rss_mib",
    ]
    print(" | ".join(columns))
    for r in rows:
        print(" | ".join(str(r.get(c, "")) for c in columns))
    result = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
        "command": "PYTHONPATH=src nice python benchmarks/bench_simulate.py",
        "rows": rows,
    }
    (HERE / "results").mkdir(exist_ok=True)
    path = HERE / "results" / "bench_simulate.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path.relative_to(HERE.parent)}")


if __name__ == "__main__":
    main()
