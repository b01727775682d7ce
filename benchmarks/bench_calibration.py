"""The sensors' calibration on the benchmark hour: the time of one estimate of every sensor's
clock offset and strength gain (:func:`flowtrack.calibration.calibrate`, which the windowed
tracker runs twice with its default sweeps, between them, in one process).

Run from the repository root (one benchmark at a time, niced: the machine is shared)::

    PYTHONPATH=src nice python benchmarks/bench_calibration.py

The hour is ``bench_windows.py``'s ``paper-1h`` (simulated once into ``--data``). The tracks
the estimate reads are the truth's vehicles (their detections of kind ``vehicle``, as a
tracker's chains hold them without satellites), so that the input needs no tracking run
and is the same for every library: a first sweep links nearly every such detection of this
free-flow hour. Each repeat times the clock offsets
(:func:`flowtrack.clocks.estimate_offsets`), the gains
(:func:`flowtrack.gains.estimate_gains`) and the whole estimate with the corrected features.
Another library's times come from the same script with that library first on
``PYTHONPATH``; compare runs made back to back, as the machine's speed drifts by a tenth
between minutes. Prints a table and writes ``benchmarks/results/bench_calibration.json``.
It measures and asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _cases import truth_labels
from _results import RESULTS_DIR, command, machine, write_json
from bench_windows import ensure_case


def main(argv=None) -> None:
    """Time the calibration ``--repeat`` times and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/flowtrack-windows"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("-o", "--output", type=Path, default=RESULTS_DIR / "bench_calibration.json")
    args = parser.parse_args(argv)

    import flowtrack
    from flowtrack import calibration, clocks, gains, io
    from flowtrack.features import detection_features
    from flowtrack.layout import Layout

    folder = ensure_case(args.data, "paper-1h")
    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    layout = Layout.from_frame(sensors)
    features = detection_features(detections, layout).reset_index(drop=True)
    truth = io.read_truth(folder, detections["det_id"].to_numpy())
    labels = truth_labels(detections, truth.detections)[1]
    n = layout.n_sensors
    rows = []
    for repeat in range(args.repeat):
        start = time.perf_counter()
        clocks.estimate_offsets(features, labels, n, clocks.MEMORY)
        offsets = time.perf_counter()
        gains.estimate_gains(features, labels, n)
        gained = time.perf_counter()
        calibration.calibrate(features, labels, n, clocks.MEMORY, True)
        done = time.perf_counter()
        rows.append(
            {
                "repeat": repeat,
                "offsets_s": offsets - start,
                "gains_s": gained - offsets,
                "calibrate_s": done - gained,
            }
        )
        print(
            f"repeat {repeat}: clock offsets {offsets - start:6.2f} s  gains "
            f"{gained - offsets:5.2f} s  calibrate {done - gained:6.2f} s",
            flush=True,
        )
    payload = {
        "benchmark": "bench_calibration",
        "command": command("bench_calibration.py", argv),
        "library": str(Path(flowtrack.__file__).resolve().parent),
        "machine": machine(),
        "case": folder.name,
        "detections": len(detections),
        "tracked": int((labels >= 0).sum()),
        "sensors": n,
        "runs": rows,
    }
    print(f"wrote {write_json(args.output, payload)}")


if __name__ == "__main__":
    main()
