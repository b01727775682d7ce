"""The ``flowtrack`` command: a thin shell over the library.

Exit codes: 0 success, 2 bad input (a contract violation or a bad option; one line on
stderr, no traceback), 1 an internal error (set ``FLOWTRACK_DEBUG=1`` for the traceback).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

from flowtrack import __version__
from flowtrack.io import ContractError
from flowtrack.solve import METHODS

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(Exception):
    """An option or argument the user must fix (exit code 2)."""


# --------------------------------------------------------------------------- commands


def _cmd_validate(args) -> int:
    from flowtrack import diagnostics, io

    sensors = io.read_sensors(args.layout)
    detections = io.read_detections(args.detections, sensors)
    report = diagnostics.survey(detections, sensors)
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.to_text())
    return EXIT_OK


def _cmd_evaluate(args) -> int:
    from flowtrack import io, metrics

    truth = io.read_truth(args.truth)
    result = io.read_result(args.result_dir, truth.detections["det_id"].to_numpy())
    scores = metrics.evaluate(result, truth, gate_m=args.gate)
    print(json.dumps(scores.to_dict(), indent=2) if args.json else scores.to_text())
    return EXIT_OK


def _cmd_solve(args) -> int:
    from flowtrack import io, solve, tracks

    sensors = io.read_sensors(args.layout)
    detections = io.read_detections(args.detections, sensors)
    options = {"motion": args.motion} if args.method == "km" else {}
    try:
        estimator = solve.tracker(args.method, **options)
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    estimator.fit(detections, sensors)
    written = io.write_result(args.output, estimator.result_)
    summary = tracks.summarise(estimator.result_)
    summary["detections"] = len(detections)
    summary["seconds"] = estimator.timings_["total"]
    summary["written"] = [str(p) for p in written]
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        speed = summary["mean_speed_mps"]
        lanes = ", ".join(f"lane {k}: {n}" for k, n in summary["vehicles_per_lane"].items())
        print(
            f"{summary['vehicles']} vehicles ({summary['tracks']} tracks) from "
            f"{len(detections)} detections, {summary['false_detections']} judged false"
        )
        print(f"mean speed {'-' if speed is None else f'{speed:.1f} m/s'}; {lanes or 'no lanes'}")
        print(f"solved by {args.method} in {summary['seconds']:.2f} s; wrote {args.output}")
    return EXIT_OK


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowtrack",
        description="Rebuild vehicle trajectories from roadside magnetic-sensor detections.",
    )
    parser.add_argument("--version", action="version", version=f"flowtrack {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "validate",
        help="check a dataset against the data contract and summarise it",
        description="Check detections and a sensor layout against the data contract, then print "
        "sensors, lane lines and lanes, detections per sensor, the time span (s), detection "
        "rates per lane line (per hour) and sensors that look wrong (too few or too many "
        "detections, clocks apparently offset). Exit 0 when valid, 2 with the first error.",
    )
    p.add_argument("detections", type=Path, help="detections table (CSV or Parquet)")
    p.add_argument("--layout", type=Path, required=True, help="sensor layout table")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_validate)

    p = sub.add_parser(
        "evaluate",
        help="score a result against ground truth",
        description="Score a result folder (assignments, tracks, trajectories) against the "
        "truth tables of a case: detection-level IDF1/IDP/IDR, track accuracy, identity "
        "switches, fragmentations, false tracks, count error, speed error (m/s), and "
        "position-level MOTA/IDF1/HOTA at 1 Hz.",
    )
    p.add_argument("result_dir", type=Path, help="folder with assignments/tracks/trajectories")
    p.add_argument("--truth", type=Path, required=True, help="folder with the truth_* tables")
    p.add_argument(
        "--gate",
        type=float,
        default=5.0,
        help="position gate for the MOT metrics, metres (default 5)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_evaluate)

    p = sub.add_parser(
        "solve",
        help="rebuild vehicle tracks from detections",
        description="Rebuild every vehicle's track from the detections and a sensor layout, and "
        "write assignments.csv (detection -> track, empty when judged false), tracks.csv (one "
        "row per track: times in s, positions in m, mean speed in m/s, lane changes) and "
        "trajectories.csv (smoothed front-bumper position in m and speed in m/s at each "
        "detection) into OUTDIR, all three or none. Methods: "
        + "; ".join(f"{m.name}: {m.description}" for m in METHODS.values())
        + ". Prints vehicles, mean speed, vehicles per lane and the time taken.",
    )
    p.add_argument("detections", type=Path, help="detections table (CSV or Parquet)")
    p.add_argument("--layout", type=Path, required=True, help="sensor layout table")
    p.add_argument(
        "-o", "--output", type=Path, required=True, metavar="OUTDIR", help="folder for the result"
    )
    p.add_argument(
        "--method", choices=list(METHODS), default="km", help="tracking method (default km)"
    )
    p.add_argument(
        "--motion",
        choices=["cv", "ca"],
        default="cv",
        help="km: Kalman motion model, constant velocity or constant acceleration (default cv)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=_cmd_solve)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ContractError, BadInput) as exc:
        print(f"flowtrack {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"flowtrack {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as exc:
        if os.environ.get("FLOWTRACK_DEBUG"):
            traceback.print_exc()
        print(
            f"flowtrack {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(set FLOWTRACK_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
