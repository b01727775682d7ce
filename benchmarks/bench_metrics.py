"""Benchmark: scoring one hour of the paper's road with :func:`flowtrack.metrics.evaluate`.

Builds a synthetic hour in NumPy (no simulator): a straight two-lane road of 1.64 km with
sensors every 15 m on its three lane lines (the Qingyuan–Lianzhou road test of Ren, Tu and
Geng), vehicles at constant speeds, some changing lanes, each detected by the sensors of the
two lines bounding its lane with probability 0.95, plus false events. The result is the truth
perturbed: identity switches between neighbours, fragmented tracks, missed assignments,
false detections absorbed into tracks and tracks made of false detections only. Then it
times ``evaluate`` with and without truth trajectories (the position-level metrics need
them), prints a table and writes JSON to ``benchmarks/results/bench_metrics.json``.

Run: ``PYTHONPATH=src nice python benchmarks/bench_metrics.py`` (``--help`` for sizes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack import io, metrics

RESULTS = Path(__file__).parent / "results"


def synthetic_hour(
    n_vehicles: int = 8000,
    length_m: float = 1640.0,
    spacing_m: float = 15.0,
    duration_s: float = 3600.0,
    p_detect: float = 0.95,
    false_share: float = 0.01,
    seed: int = 0,
):
    """Truth, perturbed result and sensors of a synthetic two-lane hour.

    Returns ``(truth, result, sensors, detections)`` in the data contract (times in seconds,
    positions in metres, speeds in m/s).
    """
    rng = np.random.default_rng(seed)
    n_lanes = 2
    x_s = np.arange(0.0, length_m + 1e-9, spacing_m)
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"s{j}_{i:03d}" for j in range(n_lanes + 1) for i in range(x_s.size)],
            "x_m": np.tile(x_s, n_lanes + 1),
            "y_m": np.repeat(np.arange(n_lanes + 1) * 3.5, x_s.size),
        }
    )
    t0 = np.sort(rng.uniform(0.0, duration_s, n_vehicles))
    speed = np.clip(rng.normal(25.0, 3.0, n_vehicles), 12.0, 40.0)
    lane0 = rng.integers(0, n_lanes, n_vehicles)
    change_x = np.where(rng.random(n_vehicles) < 0.3, rng.uniform(0, length_m, n_vehicles), np.inf)

    # Detections: every vehicle × sensor position × the two lines bounding its lane there.
    t_pass = t0[:, None] + x_s[None, :] / speed[:, None]
    lane = np.where(x_s[None, :] < change_x[:, None], lane0[:, None], 1 - lane0[:, None])
    v_idx = np.repeat(np.arange(n_vehicles), x_s.size * 2)
    i_idx = np.tile(np.repeat(np.arange(x_s.size), 2), n_vehicles)
    line = (np.repeat(lane.ravel(), 2) + np.tile([0, 1], n_vehicles * x_s.size)).astype(int)
    t_on = np.repeat(t_pass.ravel(), 2) + rng.normal(0, 0.01, v_idx.size)
    seen = rng.random(v_idx.size) < p_detect
    v_idx, i_idx, line, t_on = v_idx[seen], i_idx[seen], line[seen], t_on[seen]
    n_false = int(false_share * v_idx.size)
    f_line = rng.integers(0, n_lanes + 1, n_false)
    f_i = rng.integers(0, x_s.size, n_false)
    f_t = rng.uniform(0, duration_s + length_m / 12.0, n_false)
    vehicle = np.concatenate([v_idx, np.full(n_false, -1)])
    det_lane = np.concatenate(
        [lane.ravel()[v_idx * x_s.size + i_idx], np.minimum(f_line, n_lanes - 1)]
    )
    sensor = np.concatenate([line, f_line]) * x_s.size + np.concatenate([i_idx, f_i])
    t_on = np.concatenate([t_on, f_t])
    order = np.argsort(t_on, kind="stable")
    vehicle, sensor, t_on, det_lane = vehicle[order], sensor[order], t_on[order], det_lane[order]
    n_det = vehicle.size
    det_id = np.char.add("d", np.arange(n_det).astype(str)).astype(object)
    vehicle_id = np.char.add("v", np.arange(n_vehicles).astype(str)).astype(object)
    truth_det = pd.DataFrame(
        {
            "det_id": det_id,
            "vehicle_id": np.where(vehicle >= 0, vehicle_id[np.maximum(vehicle, 0)], ""),
            "kind": np.where(vehicle >= 0, "vehicle", "false"),
        }
    )
    detections = pd.DataFrame(
        {
            "det_id": det_id,
            "sensor_id": sensors["sensor_id"].to_numpy()[sensor],
            "t_on": t_on,
            "t_off": t_on + 0.3,
            "strength_nT": 100.0,
            "side": 0,
        }
    )
    vehicles = pd.DataFrame(
        {
            "vehicle_id": vehicle_id,
            "vtype": "car",
            "length_m": 4.5,
            "n_det": np.bincount(vehicle[vehicle >= 0], minlength=n_vehicles),
        }
    )
    # Truth trajectories at 1 Hz over the road.
    first = np.ceil(t0)
    count = (np.floor(t0 + length_m / speed) - first + 1).astype(int)
    tv = np.repeat(np.arange(n_vehicles), count)
    tt = np.repeat(first, count) + (np.arange(tv.size) - np.repeat(np.cumsum(count) - count, count))
    tx = (tt - t0[tv]) * speed[tv]
    truth_traj = pd.DataFrame(
        {
            "vehicle_id": vehicle_id[tv],
            "t": tt,
            "x_m": tx,
            "y_m": 0.0,
            "lane": np.where(tx < change_x[tv], lane0[tv], 1 - lane0[tv]).astype(np.int32),
            "speed_mps": speed[tv],
        }
    )
    truth = io.Truth(truth_det, vehicles, truth_traj)

    # The result: start from the truth, then break it the ways trackers break.
    track = vehicle.copy()
    x_det = sensors["x_m"].to_numpy()[sensor]
    # Identity switches: 5 % of vehicles swap the rest of their track with the next vehicle.
    swap = rng.choice(n_vehicles - 1, n_vehicles // 20, replace=False)
    swap_x = rng.uniform(0, length_m, swap.size)
    partner = np.full(n_vehicles, -1)
    partner[swap], partner[swap + 1] = swap + 1, swap
    cut = np.full(n_vehicles, np.inf)
    cut[swap], cut[swap + 1] = swap_x, swap_x
    is_v = vehicle >= 0
    moved = is_v & (partner[np.maximum(vehicle, 0)] >= 0) & (x_det >= cut[np.maximum(vehicle, 0)])
    track[moved] = partner[vehicle[moved]]
    # Fragments: 5 % of vehicles' tracks end at a random point and continue as a new track.
    frag = rng.choice(n_vehicles, n_vehicles // 20, replace=False)
    frag_x = np.full(n_vehicles, np.inf)
    frag_x[frag] = rng.uniform(0, length_m, frag.size)
    tail = is_v & (x_det >= frag_x[np.maximum(track, 0)])
    track[tail] += n_vehicles
    # Missed: 2 % of true detections judged false.
    track[is_v & (rng.random(n_det) < 0.02)] = -1
    # Half the false detections absorbed by the track of the vehicle passing near them.
    false_idx = np.flatnonzero(~is_v)
    absorbed = false_idx[: false_idx.size // 2]
    near = np.searchsorted(t0, t_on[absorbed] - x_det[absorbed] / speed.mean())
    track[absorbed] = np.clip(near, 0, n_vehicles - 1)
    # False tracks: the other half, five consecutive false detections per track.
    rest = false_idx[false_idx.size // 2 :]
    track[rest] = 2 * n_vehicles + np.arange(rest.size) // 5

    track_id = np.where(track >= 0, np.char.add("k", np.maximum(track, 0).astype(str)), "")
    assignments = pd.DataFrame({"det_id": det_id, "track_id": track_id.astype(object)})
    in_track = track >= 0
    traj = pd.DataFrame(
        {
            "track_id": track_id[in_track].astype(object),
            "t": t_on[in_track],
            "x_m": x_det[in_track],
            "lane": det_lane[in_track].astype(np.int32),
            "speed_mps": np.where(is_v, speed[np.maximum(vehicle, 0)], 20.0)[in_track]
            + rng.normal(0, 1.0, in_track.sum()),
        }
    )
    grouped = traj.groupby("track_id", sort=True)
    tracks = pd.DataFrame(
        {
            "t_start": grouped["t"].min(),
            "t_end": grouped["t"].max(),
            "x_start_m": grouped["x_m"].min(),
            "x_end_m": grouped["x_m"].max(),
            "n_detections": grouped.size(),
            "mean_speed_mps": grouped["speed_mps"].mean(),
            "lane_changes": 0,
        }
    ).reset_index()
    result = io.Result(assignments, tracks, traj)
    return truth, result, sensors, detections


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vehicles", type=int, default=8000, help="vehicles in the hour")
    parser.add_argument("--length-m", type=float, default=1640.0, help="road length, metres")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per variant (best kept)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_metrics.json")
    args = parser.parse_args(argv)

    t = time.perf_counter()
    truth, result, sensors, detections = synthetic_hour(
        n_vehicles=args.vehicles, length_m=args.length_m, seed=args.seed
    )
    build_s = time.perf_counter() - t
    variants = {
        "with trajectories": truth,
        "without trajectories": replace(truth, trajectories=None),
    }
    rows = []
    for name, case in variants.items():
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            scores = metrics.evaluate(result, case, sensors=sensors, detections=detections)
            times.append(time.perf_counter() - t)
        d = scores.to_dict()
        rows.append(
            {
                "variant": name,
                "evaluate_s_best": min(times),
                "evaluate_s_all": times,
                "detections": len(truth.detections),
                "vehicles": d["n_vehicles"],
                "tracks": d["n_tracks"],
                "truth_samples": d["n_truth_samples"],
                "idf1": d["idf1"],
                "track_accuracy": d["track_accuracy"],
                "id_switches": d["id_switches"],
                "fragmentations": d["fragmentations"],
                "false_tracks": d["false_tracks"],
                "mota": d["mota"],
                "pos_idf1": d["pos_idf1"],
                "hota": d["hota"],
                "mot_split_ids": d["mot_split_ids"],
            }
        )
    print(
        f"synthetic hour built in {build_s:.1f} s "
        f"({len(truth.detections):,} detections, {args.vehicles:,} vehicles)"
    )
    cols = [
        "variant",
        "evaluate_s_best",
        "detections",
        "tracks",
        "idf1",
        "track_accuracy",
        "mota",
        "pos_idf1",
        "hota",
        "mot_split_ids",
    ]
    print(pd.DataFrame(rows)[cols].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    payload = {
        "benchmark": "bench_metrics",
        "machine": {
            "load_average_1_5_15": os.getloadavg(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "processor": platform.processor(),
            "numpy": np.__version__,
            "pandas": pd.__version__,
        },
        "params": {k: v for k, v in vars(args).items() if k != "out"},
        "build_s": build_s,
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(args.out)
    print(f"peak memory {payload['peak_rss_gb']:.2f} GB; wrote {args.out}")


if __name__ == "__main__":
    main()
