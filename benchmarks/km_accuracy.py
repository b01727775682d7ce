"""Accuracy of the KM baseline on simulated cases: the figures every other method is compared to.

Run from the repository root (needs the simulator and the metrics, ``flowtrack.simulate`` and
``flowtrack.metrics``)::

    PYTHONPATH=src nice /work/venv/bin/python benchmarks/km_accuracy.py

Cases: ``free`` and ``stopgo`` on the simulator's default road (1.6 km, two lanes, sensors
every 15 m on three lines, the default faults), 10 minutes each, seeds 1–3, cached under
``$FLOWTRACK_BENCH_CACHE`` or /tmp/flowtrack-bench. Variants: the paper's CV model, CA, and
CV with one self-training pass (``refit=1``: the link model re-estimated from the first pass
with :func:`flowtrack.costs.fit_link_model`), all on the default link model; and, as a
ceiling for the parameters, CV on the link model fitted on each case's truth. Scores are
those of :func:`flowtrack.metrics.evaluate`. Prints a table (mean over seeds) and writes
``benchmarks/results/km_accuracy.json`` with every run. It measures and asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from _cases import simulated_case
from _results import RESULTS_DIR, machine, write_json

SCENARIOS = ("free", "stopgo")
VARIANTS = {
    "cv": {"motion": "cv"},
    "ca": {"motion": "ca"},
    "cv refit": {"motion": "cv", "refit": 1},
    "cv truth-fitted": {"motion": "cv"},
}
SCORES = ("idf1", "track_accuracy", "id_switches", "fragmentations", "mota", "hota")


def run(folder: Path, variant: str) -> dict:
    """Solve one case with one variant and score it."""
    from flowtrack import costs, features, io, metrics
    from flowtrack.km import DEFAULT_MODEL, KMTracker
    from flowtrack.layout import Layout

    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    truth = io.read_truth(folder)
    options = dict(VARIANTS[variant])
    if variant.endswith("truth-fitted"):
        geo = Layout.from_frame(sensors)
        vehicle = truth.detections.set_index("det_id").loc[detections["det_id"], "vehicle_id"]
        feats = features.detection_features(detections, geo)
        options["model"] = costs.fit_link_model(feats, geo, vehicle.to_numpy(), base=DEFAULT_MODEL)
    tracker = KMTracker(**options).fit(detections, sensors)
    scores = metrics.evaluate(tracker.result_, truth, sensors=sensors).to_dict()
    return {
        "detections": len(detections),
        "seconds": tracker.timings_["total"],
        **{k: scores[k] for k in SCORES},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated seeds")
    parser.add_argument("--duration", type=float, default=600.0, help="seconds per case")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "km_accuracy.json")
    args = parser.parse_args(argv)

    rows = []
    for scenario in SCENARIOS:
        for seed in (int(s) for s in args.seeds.split(",")):
            name = f"{scenario}-{args.duration:g}s-seed{seed}"
            folder = simulated_case(name, scenario=scenario, duration_s=args.duration, seed=seed)
            for variant in VARIANTS:
                row = {"scenario": scenario, "seed": seed, "variant": variant}
                rows.append({**row, **run(folder, variant)})
                print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    table = pd.DataFrame(rows).groupby(["scenario", "variant"], sort=False)
    mean = table[["detections", "seconds", *SCORES]].mean()
    print(mean.to_string(float_format="{:.4f}".format))
    payload = {
        "benchmark": "KM baseline accuracy on simulated cases (default faults)",
        "command": "PYTHONPATH=src nice python benchmarks/km_accuracy.py",
        "machine": machine(),
        "duration_s": args.duration,
        "mean": mean.reset_index().to_dict(orient="records"),
        "runs": rows,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
