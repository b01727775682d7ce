"""Where the flow tracker loses identity: the lost detections of bench_accuracy's cases by
truth kind, by where they went, and, for those taken into another vehicle's chain, by how
that vehicle drove beside this one.

Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_errors.py      # ~2 min

Cases: those of ``bench_accuracy.py`` (the simulator's ``free``, ``dense`` and ``stopgo`` on
the paper's road, 5 min, seeds 1–3, default faults), tracked by the default flow. A truth
vehicle's *own* track is the track holding most of its detections (ties: the lower track
id); a *lost* detection is one of its detections (kinds ``vehicle``, ``split``, ``merged``,
``far_lane``) anywhere else. Where it went: ``left out`` (judged false), ``satellite`` (hung
beside another track's chain, :mod:`flowtrack.satellites`) or ``chain`` (in another track's
chain). For the lost ``vehicle`` detections in a chain, the other track's own vehicle (the
vehicle holding most of that track's detections) is compared at the detection's place:
``own`` when it is the same vehicle (its track broke into pieces), else ``same lane`` or
``adjacent`` by the truth trajectories' lanes, and ``|dt|`` (s), how far apart in time the
two vehicles passed that place. Also ``merged_held``: the share of merged reports (one
event of two overlapping vehicles, owned by the stronger) that sit in their owner's track.

Prints the shares per scenario (mean over seeds) and writes
``benchmarks/results/bench_errors.json``. Measures, never asserts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from _cases import PAPER_ROAD, paper_case
from _results import RESULTS_DIR, command, machine, write_json

SCENARIOS = ("free", "dense", "stopgo")
REAL = ("vehicle", "split", "merged", "far_lane")


def majority(owner: pd.Series, by: pd.Series) -> pd.Series:
    """For each value of ``by``, the most frequent value of ``owner`` (ties: the lowest)."""
    counts = pd.DataFrame({"by": by.to_numpy(), "owner": owner.to_numpy()}).value_counts()
    counts = counts.reset_index().sort_values(["by", "count", "owner"], ascending=[1, 0, 1])
    return counts.drop_duplicates("by").set_index("by")["owner"]


def passing_time(trajectories: pd.DataFrame, vehicle: np.ndarray, x: np.ndarray):
    """Time (s) and lane at which each ``vehicle`` passes ``x`` (m), from its truth
    trajectory: the time linearly interpolated, the lane of the nearest sample."""
    t = np.full(x.size, np.nan)
    lane = np.full(x.size, -1)
    rows = pd.Series(np.arange(x.size)).groupby(vehicle)
    for v, g in trajectories.groupby("vehicle_id", sort=False):
        if v not in rows.groups:
            continue
        at = rows.groups[v].to_numpy()
        xs = g["x_m"].to_numpy()
        t[at] = np.interp(x[at], xs, g["t"].to_numpy())
        near = np.clip(np.searchsorted(xs, x[at]), 0, xs.size - 1)
        lane[at] = g["lane"].to_numpy()[near]
    return t, lane


def lost_detections(folder: Path) -> tuple[pd.DataFrame, pd.Series]:
    """The lost detections of one case under the default flow, and how many truth detections
    of each kind it has."""
    from flowtrack import io, solve

    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    truth = io.read_truth(folder)
    tracker = solve.tracker("flow").fit(detections, sensors)
    frame = pd.DataFrame(
        {
            "det_id": detections["det_id"].to_numpy(),
            "x_m": detections["sensor_id"].map(sensors.set_index("sensor_id")["x_m"]).to_numpy(),
            "track": tracker.labels_,
            "satellite": tracker.satellite_,
        }
    ).merge(truth.detections, on="det_id")
    real = frame[frame["kind"].isin(REAL)]
    tracked = real[real["track"] >= 0]
    own = majority(tracked["track"], tracked["vehicle_id"])
    owner = majority(tracked["vehicle_id"], tracked["track"])
    lost = real[real["track"].to_numpy() != real["vehicle_id"].map(own).fillna(-1).to_numpy()]
    where = np.where(
        lost["track"] < 0, "left out", np.where(lost["satellite"], "satellite", "chain")
    )
    lost = lost.assign(where=where, other=lost["track"].map(owner).to_numpy())
    swaps = (lost["where"] == "chain") & (lost["kind"] == "vehicle") & lost["other"].notna()
    x = lost["x_m"].to_numpy()
    t_self, lane_self = passing_time(truth.trajectories, lost["vehicle_id"].to_numpy(), x)
    t_other, lane_other = passing_time(truth.trajectories, lost["other"].to_numpy(), x)
    relation = np.where(lane_self == lane_other, "same lane", "adjacent")
    relation = np.where(lost["other"].to_numpy() == lost["vehicle_id"].to_numpy(), "own", relation)
    lost = lost.assign(
        relation=np.where(swaps, relation, ""),
        dt_s=np.where(swaps & (relation != "own"), np.abs(t_other - t_self), np.nan),
    )
    return lost, real["kind"].value_counts()


def summarise_case(lost: pd.DataFrame, kinds: pd.Series) -> dict:
    """Shares of one case's truth detections (``kinds``: how many of each kind) and of its
    lost ones; ``merged_held``: the share of merged reports in their owner's track."""
    n_truth = int(kinds.sum())
    out = {"truth_detections": n_truth, "lost_share": len(lost) / max(n_truth, 1)}
    n_merged = int(kinds.get("merged", 0))
    out["merged_held"] = 1.0 - int((lost["kind"] == "merged").sum()) / max(n_merged, 1)
    for (kind, where), n in lost.groupby(["kind", "where"]).size().items():
        out[f"{kind} / {where}"] = n / max(len(lost), 1)
    swaps = lost[lost["relation"] != ""]
    for relation in ("adjacent", "same lane", "own"):
        part = swaps[swaps["relation"] == relation]
        out[f"chain vehicle: {relation}"] = len(part) / max(len(swaps), 1)
        if relation != "own":
            median = float(part["dt_s"].median()) if len(part) else np.nan
            out[f"median |dt| s, {relation}"] = median
    return out


def _records(frame: pd.DataFrame) -> list[dict]:
    """Rows as dicts, NaN (no such lost detection) as ``null``."""
    return frame.astype(object).where(frame.notna(), None).to_dict(orient="records")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated simulator seeds")
    parser.add_argument("--duration", type=float, default=300.0, help="seconds per case")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_errors.json")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    for scenario in SCENARIOS:
        for seed in seeds:
            folder = paper_case(scenario, seed, args.duration)
            lost, kinds = lost_detections(folder)
            rows.append({"scenario": scenario, "seed": seed, **summarise_case(lost, kinds)})
            print(f"{scenario} seed {seed}: {len(lost)} of {int(kinds.sum())} lost", flush=True)
    runs = pd.DataFrame(rows)
    shares = [c for c in runs.columns if " / " in c]
    runs[shares] = runs[shares].fillna(0.0)
    mean = runs.drop(columns="seed").groupby("scenario", sort=False).mean()
    print("\nMean over seeds (lost_share: of the truth detections; the rest: of the lost ones)")
    print(mean.T.to_string(float_format="{:.3f}".format))
    payload = {
        "benchmark": "bench_errors: where the flow tracker loses identity",
        "command": command("bench_errors.py", argv),
        "machine": machine(),
        "road": PAPER_ROAD,
        "duration_s": args.duration,
        "seeds": seeds,
        "mean": _records(mean.reset_index()),
        "runs": _records(runs),
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
