"""Build and solve time of the global tracker per solver backend, 1e3 to 1e6 detections.

Scenes: the paper's road (two lanes, three lane lines, sensors every 15 m over 1.64 km),
vehicles arriving per lane at random headways with their own desired speed, slowed behind a
slower leader (no overtaking: a vehicle passes each sensor at least ``min_headway_s`` after
its leader), detected on both lines of their lane with misses, wrong side readings, timing
noise and false events. ``free``: 25 m/s ± 10 %, 1,800 veh/h/lane; ``congested``: 6 m/s ±
30 %, 2,000 veh/h/lane, min headway 1.5 s. The duration sets the detection count. With
``--case DIR`` a simulator case (``detections.csv``, ``sensors.csv``) is timed instead.

Each (scene, size, backend) runs in its own process so that its peak memory (max RSS) is its
own. Prints a table and writes ``benchmarks/results/bench_flow.json``.

Usage::

    nice python benchmarks/bench_flow.py                 # full grid (~10 min)
    nice python benchmarks/bench_flow.py --quick         # 1e3 and 1e4 only
    nice python benchmarks/bench_flow.py --case /tmp/flow-cases/free
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from _results import peak_rss_mib

RESULTS = Path(__file__).resolve().parent / "results"

SCENES = {
    "free": {"speed_mps": 25.0, "speed_cv": 0.10, "flow_veh_h": 1800.0, "min_headway_s": 1.0},
    "congested": {"speed_mps": 6.0, "speed_cv": 0.30, "flow_veh_h": 2000.0, "min_headway_s": 1.5},
}

# Largest size each backend is run at (the anchors' timings: networkx 13-18 s and Clarabel
# 26-61 s at 1e4, cvxpy + HiGHS 40-89 s at 1e5).
LIMITS = {"ortools": 10**6, "networkx": 10**4, "highs": 10**5, "clarabel": 10**4}


def road_scene(
    n_detections: int,
    scene: str,
    seed: int = 0,
    length_m: float = 1640.0,
    spacing_m: float = 15.0,
    p_miss: float = 0.05,
    p_side_error: float = 0.05,
    false_per_sensor_h: float = 1.0,
    timing_sd_s: float = 0.02,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(sensors, detections) of about ``n_detections`` detections (see the module docstring)."""
    p = SCENES[scene]
    rng = np.random.default_rng(seed)
    x = np.arange(0.0, length_m, spacing_m)
    lines = np.arange(3)
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"s{j}-{i:04d}" for j in lines for i in range(x.size)],
            "x_m": np.tile(x, lines.size),
            "y_m": np.repeat(lines * 3.5, x.size),
            "line": np.repeat(lines, x.size),
        }
    )
    per_vehicle = 2 * x.size * (1 - p_miss)
    duration = n_detections / per_vehicle / (2 * p["flow_veh_h"]) * 3600.0
    frames = []
    for lane in range(2):
        n_veh = max(round(duration * p["flow_veh_h"] / 3600.0), 1)
        arrive = np.cumsum(rng.exponential(3600.0 / p["flow_veh_h"], n_veh))
        speed = p["speed_mps"] * np.exp(p["speed_cv"] * rng.standard_normal(n_veh))
        length = np.where(rng.random(n_veh) < 0.1, rng.uniform(12, 18, n_veh), 4.5)
        free = arrive[:, None] + x[None, :] / speed[:, None]
        # No overtaking: t_k(x) = max(free_k(x), t_{k-1}(x) + h) by a cumulative max.
        h = p["min_headway_s"] * np.arange(n_veh)[:, None]
        t = np.maximum.accumulate(free - h, axis=0) + h
        local_v = spacing_m / np.maximum(np.diff(t, axis=1, append=t[:, -1:] + 1e-3), 1e-3)
        local_v[:, -1] = local_v[:, -2] if x.size > 1 else speed
        for line in (lane, lane + 1):
            keep = rng.random(t.shape) >= p_miss
            veh, sec = np.nonzero(keep)
            occ = (length[veh] + 2.0) / local_v[veh, sec]
            side = np.where(line == lane, 1, -1) * np.where(
                rng.random(veh.size) < p_side_error, -1, 1
            )
            frames.append(
                pd.DataFrame(
                    {
                        "sensor": line * x.size + sec,
                        "t_on": t[veh, sec] + rng.normal(0, timing_sd_s, veh.size),
                        "occ": occ,
                        "strength_nT": np.exp(rng.normal(5.0, 0.6, n_veh))[veh]
                        * np.exp(rng.normal(0, 0.15, veh.size)),
                        "side": side,
                    }
                )
            )
    span = max(f["t_on"].max() for f in frames)
    n_false = rng.poisson(false_per_sensor_h * len(sensors) * span / 3600.0)
    frames.append(
        pd.DataFrame(
            {
                "sensor": rng.integers(0, len(sensors), n_false),
                "t_on": rng.uniform(0, span, n_false),
                "occ": rng.uniform(0.1, 1.0, n_false),
                "strength_nT": np.exp(rng.normal(4.0, 1.0, n_false)),
                "side": rng.choice([-1, 1], n_false),
            }
        )
    )
    det = pd.concat(frames, ignore_index=True).sort_values("t_on", kind="stable")
    detections = pd.DataFrame(
        {
            "det_id": [f"d{i}" for i in range(len(det))],
            "sensor_id": sensors["sensor_id"].to_numpy()[det["sensor"].to_numpy()],
            "t_on": det["t_on"].to_numpy(),
            "t_off": det["t_on"].to_numpy() + det["occ"].to_numpy(),
            "strength_nT": det["strength_nT"].to_numpy(),
            "side": det["side"].to_numpy().astype(np.int8),
        }
    )
    return sensors, detections


def run_one(scene: str, size: int, solver: str, case: str | None) -> dict:
    """Build and solve once; returns timings (s), sizes and peak memory (MiB)."""
    from flowtrack.costs import LinkModel
    from flowtrack.features import detection_features
    from flowtrack.graph import build_graph
    from flowtrack.layout import Layout
    from flowtrack.solvers import solve_flow

    if case:
        from flowtrack import io

        sensors = io.read_sensors(Path(case) / "sensors.csv")
        detections = io.read_detections(Path(case) / "detections.csv", sensors)
    else:
        sensors, detections = road_scene(size, scene)
    layout = Layout.from_frame(sensors)
    model = LinkModel()
    start = time.perf_counter()
    features = detection_features(detections, layout, model.effective_length_m)
    graph = build_graph(detections, layout, model, features=features)
    build = time.perf_counter() - start
    solution = solve_flow(graph, solver)
    return {
        "scene": "case" if case else scene,
        "solver": solver,
        "detections": len(detections),
        "nodes": graph.n_nodes,
        "edges": graph.n_edges,
        "graph_mib": graph.nbytes / 2**20,
        "build_s": build,
        "solve_s": solution.solve_time_s,
        "tracks": solution.n_tracks,
        "objective_nats": solution.objective,
        "repaired": solution.repaired,
        "peak_rss_mib": peak_rss_mib(),
    }


def _slope(rows: list[dict], key: str) -> float:
    """Least-squares slope of log time on log size, over sizes >= 5e3 where two exist."""
    n = np.array([r["detections"] for r in rows], dtype=float)
    t = np.array([r[key] for r in rows], dtype=float)
    ok = (n >= 5000) & (t > 0)
    if ok.sum() < 2:
        ok = t > 0
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(n[ok]), np.log(t[ok]), 1)[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="sizes 1e3 and 1e4 only")
    parser.add_argument("--sizes", type=float, nargs="*", help="detection counts")
    parser.add_argument("--solvers", nargs="*", default=list(LIMITS), help="backends")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), help="scenes")
    parser.add_argument("--case", help="time a simulator case folder instead")
    parser.add_argument(
        "--one", nargs=3, metavar=("SCENE", "SIZE", "SOLVER"), help=argparse.SUPPRESS
    )
    parser.add_argument("-o", "--output", type=Path, default=RESULTS / "bench_flow.json")
    args = parser.parse_args(argv)
    if args.one:
        scene, size, solver = args.one
        print(json.dumps(run_one(scene, int(float(size)), solver, args.case)))
        return 0

    sizes = [int(s) for s in args.sizes] if args.sizes else [10**3, 10**4, 10**5, 10**6]
    if args.quick:
        sizes = [s for s in sizes if s <= 10**4]
    scenes = ["case"] if args.case else args.scenes
    rows = []
    for scene in scenes:
        for solver in args.solvers:
            for size in [0] if args.case else sizes:
                if size > LIMITS[solver]:
                    continue
                cmd = [sys.executable, __file__, "--one", scene, str(size), solver]
                cmd += ["--case", args.case] if args.case else []
                done = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if done.returncode != 0:
                    print(f"{scene} {size} {solver}: failed\n{done.stderr[-2000:]}")
                    continue
                row = json.loads(done.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(
                    f"{row['scene']:>9} {solver:>8} {row['detections']:>9} det "
                    f"{row['edges']:>10} edges  build {row['build_s']:8.3f} s  "
                    f"solve {row['solve_s']:8.3f} s  peak {row['peak_rss_mib']:7.0f} MiB",
                    flush=True,
                )
    table = pd.DataFrame(rows)
    slopes = {}
    for (scene, solver), group in table.groupby(["scene", "solver"]) if rows else []:
        records = group.to_dict("records")
        slopes[f"{scene}/{solver}"] = {
            "build": _slope(records, "build_s"),
            "solve": _slope(records, "solve_s"),
        }
    if rows:
        print()
        print(
            table[
                ["scene", "solver", "detections", "edges", "build_s", "solve_s", "peak_rss_mib"]
            ].to_string(index=False, float_format=lambda v: f"{v:.3f}")
        )
        print("\nlog-log slope of time vs detections (sizes >= 5e3, else all):")
        for key, s in slopes.items():
            print(f"  {key:>20}: build {s['build']:.2f}  solve {s['solve']:.2f}")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "machine": {
                    "python": platform.python_version(),
                    "cpus": __import__("os").cpu_count(),
                },
                "runs": rows,
                "slopes": slopes,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
