"""The ``flowtrack`` command: a thin shell over the library.

Exit codes: 0 success, 2 bad input (a contract violation or a bad option; one line on
stderr, no traceback), 1 an internal error (set ``FLOWTRACK_DEBUG=1`` for the traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import traceback
from pathlib import Path

from flowtrack import __version__
from flowtrack.io import ContractError
from flowtrack.multicommodity import LP_SOLVERS, InputTooLarge
from flowtrack.solve import METHODS
from flowtrack.solvers import SOLVERS
from flowtrack.windows import OVERLAP_S, WINDOW_S, available_jobs

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(Exception):
    """An option or argument the user must fix (exit code 2)."""


def _writable_dir(path, option: str = "-o") -> Path:
    """``path`` as a directory results can be written into, made if missing: checked before
    the work, so that a path that cannot take them fails at once, not after a long solve."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BadInput(f"{option} {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise BadInput(f"{option} {path}: cannot write there ({exc.strerror or exc})") from exc
    return path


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

    if not (math.isfinite(args.gate) and args.gate > 0):
        raise BadInput(f"--gate must be a positive distance in metres, got {args.gate}")
    layout = args.layout or io.find_table(args.truth, "sensors", required=False)
    sensors = io.read_sensors(layout) if layout else None
    found = io.find_table(args.truth, "detections", required=False)
    detections = io.read_detections(found, sensors) if found else None
    truth = io.read_truth(args.truth, None if found is None else detections["det_id"].to_numpy())
    try:
        result = io.read_result(args.result_dir, truth.detections["det_id"].to_numpy())
    except ContractError as exc:
        if found is not None:
            raise
        # Without a detections table the truth's rows are the detections: it may be the short one.
        raise BadInput(
            f"{exc} (the detections are the rows of the truth's truth_detections, "
            f"{args.truth} holding no detections table)"
        ) from exc
    scores = metrics.evaluate(
        result, truth, gate_m=args.gate, sensors=sensors, detections=detections
    )
    print(json.dumps(scores.to_dict(), indent=2) if args.json else scores.to_text())
    return EXIT_OK


def _cmd_simulate(args) -> int:
    from flowtrack import simulate, units

    if args.print_config:
        settings = {"scenario": args.scenario} if args.scenario else {}
        print(simulate.config_text(simulate.build_config(settings)), end="")
        return EXIT_OK
    if args.output is None:
        raise BadInput("-o/--output DIR is required (unless --print-config)")
    settings: dict = {}
    try:
        if args.config:
            settings = simulate.read_config_file(args.config)
        given = {
            "scenario": args.scenario,
            "seed": args.seed,
            "duration_s": None if args.duration is None else units.duration_s(args.duration),
            "trajectories": None if args.trajectories is None else str(args.trajectories),
        }
        road = {
            "n_lanes": args.lanes,
            "length_m": None if args.length is None else units.distance_m(args.length),
        }
        layout = {
            "spacing_m": None if args.spacing is None else units.distance_m(args.spacing),
            "stagger_m": None if args.stagger is None else units.distance_m(args.stagger),
        }
        given = {k: v for k, v in given.items() if v is not None}
        for name, section in (("road", road), ("layout", layout)):
            section = {k: v for k, v in section.items() if v is not None}
            if section:
                given[name] = section
        if args.demand is not None:
            given["traffic"] = {"demand_veh_h_lane": args.demand}
        if args.trajectories is not None and (args.lanes is not None or args.length):
            raise BadInput("--lanes and --length come from the --trajectories file")
        config = simulate.build_config(simulate._deep_merge(settings, given))
    except (ValueError, simulate.ConfigError) as exc:
        raise BadInput(str(exc)) from exc
    _writable_dir(args.output)
    sim = simulate.simulate(config)
    paths = sim.write(args.output)
    if args.plot:
        from flowtrack.plot import save_time_space

        paths.append(
            save_time_space(
                Path(args.output) / "time_space.png",
                sim.truth.trajectories,
                title=(
                    f"truth of {Path(config.trajectories).name}"
                    if config.trajectories
                    else f"truth, scenario {config.scenario}, seed {config.seed}"
                ),
            )
        )
    report = simulate.summary(sim)
    report["written"] = [str(p) for p in paths]
    print(json.dumps(report, indent=2))
    return EXIT_OK


def _solve_options(args, n_detections: int = 0) -> dict:
    """The chosen method's estimator parameters from the command line (``n_detections``:
    the input's size, for the default ``--jobs``)."""
    from flowtrack import units
    from flowtrack.costs import LinkModel

    flow_only = {
        "--window": args.window,
        "--overlap": args.overlap,
        "--jobs": args.jobs,
        "--sweeps": args.sweeps,
        "--clock-memory": args.clock_memory,
        "--no-exchanges": args.no_exchanges or None,
        "--no-follow": args.no_follow or None,
        "--no-gains": args.no_gains or None,
        "--calibrate-once": args.calibrate_once or None,
    }
    if args.method != "flow":
        given = [name for name, value in flow_only.items() if value is not None]
        if given:
            raise BadInput(f"{', '.join(given)}: only for --method flow")
    if args.method == "km":
        if args.solver is not None:
            raise BadInput("--solver: only for --method flow or lp")
        return {"motion": args.motion or "cv"}
    if args.motion not in (None, "cv"):
        raise BadInput(
            f"--motion ca: the {args.method} method's track states are constant-velocity"
        )
    if args.method == "lp":
        if args.solver not in (None, *LP_SOLVERS):
            raise BadInput(f"--solver {args.solver}: --method lp takes {' or '.join(LP_SOLVERS)}")
        return {"solver": args.solver or "highs"}
    try:
        # Only an option not given takes the default: an empty one is an error.
        window = units.duration_s(f"{WINDOW_S}s" if args.window is None else args.window)
        overlap = units.duration_s(f"{OVERLAP_S}s" if args.overlap is None else args.overlap)
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    if args.clock_memory is not None and args.clock_memory < 0:
        raise BadInput(f"--clock-memory must be a number of vehicles >= 0, got {args.clock_memory}")
    if not window > 0 or not 0 <= overlap < window:
        raise BadInput(f"need --window > 0 and 0 <= --overlap < --window, got {window}, {overlap}")
    if args.sweeps is not None and args.sweeps < 1:
        raise BadInput(f"--sweeps must be 1 or more, got {args.sweeps}")
    if args.sweeps == 1:
        # One sweep is costed from the bare detections: nothing to calibrate, no track to
        # follow or to exchange tails with.
        moot = ["--clock-memory", "--no-exchanges", "--no-follow", "--no-gains", "--calibrate-once"]
        given = [name for name in moot if flow_only[name] is not None]
        if given:
            raise BadInput(
                f"{', '.join(given)}: not with --sweeps 1, which calibrates nothing and "
                "neither follows nor exchanges tracks"
            )
    return {
        "window_s": window,
        "overlap_s": overlap,
        "solver": args.solver,
        "n_jobs": args.jobs or available_jobs(n_detections),
        **({} if args.sweeps is None else {"n_passes": args.sweeps}),
        **({"calibrate_clocks": False} if args.sweeps == 1 else {}),
        **({} if args.clock_memory is None else {"clock_memory": args.clock_memory or None}),
        **({"exchanges": False} if args.no_exchanges else {}),
        **({"model": LinkModel(follow_speed_mps=0.0)} if args.no_follow else {}),
        **({"calibrate_gains": False} if args.no_gains else {}),
        **({"recalibrate": False} if args.calibrate_once else {}),
    }


class _WindowBar:
    """A tqdm bar over windows on stderr: only on a terminal, only after 2 s."""

    def __init__(self):
        from tqdm import tqdm

        self.bar = tqdm(
            desc="windows",
            unit="window",
            file=sys.stderr,
            delay=2.0,
            disable=not sys.stderr.isatty(),
            leave=False,
        )

    def __call__(self, done: int, total: int) -> None:
        self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def _cmd_solve(args) -> int:
    from flowtrack import io, solve, tracks

    sensors = io.read_sensors(args.layout)
    detections = io.read_detections(args.detections, sensors)
    options = _solve_options(args, len(detections))
    out = _writable_dir(args.output)
    bar = _WindowBar() if args.method == "flow" else None
    if bar is not None:
        options["progress"] = bar
    try:
        estimator = solve.tracker(args.method, **options)
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    try:
        estimator.fit(detections, sensors)
    except InputTooLarge as exc:
        raise BadInput(str(exc)) from exc
    finally:
        if bar is not None:
            bar.close()
    written = io.write_result(out, estimator.result_)
    picture = out / "time_space.png"
    if args.plot:
        from flowtrack import plot

        figure = plot.result_time_space(estimator.result_, detections, sensors)
        written.append(plot.save_figure(picture, figure))
    elif picture.exists():
        # Another run's picture (an earlier solve's, or the truth's of `simulate --plot`).
        print(
            f"note: {picture} was not redrawn (no --plot): it does not show this result",
            file=sys.stderr,
        )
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
            f"{summary['vehicles']} vehicles (tracks of 3 or more detections; "
            f"{summary['tracks']} tracks in all) from {len(detections)} detections, "
            f"{summary['false_detections']} judged false"
        )
        print(f"mean speed {'-' if speed is None else f'{speed:.1f} m/s'}; {lanes or 'no lanes'}")
        print(f"solved by {args.method} in {summary['seconds']:.2f} s; wrote {args.output}")
    return EXIT_OK


def _cmd_compare(args) -> int:
    from flowtrack import compare, units

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.output is not None:
        _writable_dir(args.output)
    try:
        window = units.duration_s(args.window)
        if not window > 0:
            raise ValueError(f"--window must be a positive duration, got {args.window}")
        table = compare.compare(args.case_dir, methods=methods, window_s=window, out=args.output)
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    if args.json:
        print(json.dumps(compare.to_json(table), indent=2))
    else:
        print(compare.to_text(table))
        if args.output is not None:
            print(f"wrote {args.output}")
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
        "detections, a median field strength under 1/1.5 or over 1.5 times the neighbours' "
        "on the line, clocks apparently offset). Exit 0 when valid, 2 with the first error.",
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
        "position-level MOTA/IDF1/HOTA at 1 Hz. When TRUTH_DIR also holds the case's "
        "sensors and detections tables, position samples are limited to the sensor-covered "
        "stretch and identity switches follow the detections' t_on order.",
    )
    p.add_argument("result_dir", type=Path, help="folder with assignments/tracks/trajectories")
    p.add_argument(
        "--truth",
        type=Path,
        required=True,
        metavar="TRUTH_DIR",
        help="folder with the truth_* tables (a case folder)",
    )
    p.add_argument(
        "--layout",
        type=Path,
        metavar="SENSORS",
        help="sensor layout (default: TRUTH_DIR/sensors.csv or .parquet when present)",
    )
    p.add_argument(
        "--gate",
        type=float,
        default=5.0,
        metavar="M",
        help="position gate for the MOT metrics, metres (default 5)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_evaluate)

    p = sub.add_parser(
        "simulate",
        help="simulate a road with magnetic sensors and write a case with ground truth",
        description="Simulate traffic (IDM car-following, MOBIL lane changes) on a straight "
        "road, or read external trajectories, lay magnetic sensors on every lane line and "
        "write the case: sensors.csv, detections.csv, truth_detections.csv, "
        "truth_vehicles.csv, truth_trajectories.csv and simulation.toml (the full "
        "configuration). Durations accept 60s, 10min, 1h or plain seconds; distances 15m, "
        "1.6km or plain metres. Options override the config file, which overrides the "
        "scenario's preset. Prints a JSON summary.",
    )
    p.add_argument("-o", "--output", type=Path, help="case folder to write")
    p.add_argument(
        "--scenario",
        choices=("free", "dense", "stopgo"),
        help="traffic preset: free (1,500 veh/h/lane), dense (1,900, at capacity), stopgo "
        "(1,500 with a recurring lane closure: stop-and-go waves); default free",
    )
    p.add_argument("--duration", help="recorded time (default 10min; external: whole file)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--lanes", type=int, help="number of lanes (default 2)")
    p.add_argument("--length", help="road length (default 1.6km)")
    p.add_argument("--spacing", help="sensor spacing along a line (default 15m)")
    p.add_argument("--stagger", help="shift of every other line (default 0m)")
    p.add_argument("--demand", type=float, help="arrivals, veh/h/lane (default: the scenario's)")
    p.add_argument(
        "--trajectories",
        type=Path,
        help="drive the sensors with external trajectories: NGSIM-style CSV or SUMO FCD "
        "(XML or CSV); see flowtrack.external for the columns",
    )
    p.add_argument("--config", type=Path, help="TOML or YAML file of settings")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the full configuration (defaults of --scenario) with units and sources",
    )
    p.add_argument("--plot", action="store_true", help="also write time_space.png (truth)")
    p.set_defaults(run=_cmd_simulate)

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
        "--method", choices=list(METHODS), default="flow", help="tracking method (default flow)"
    )
    p.add_argument(
        "--window",
        help=f"flow: window length, e.g. 60s or 2min (default {WINDOW_S:g} s); longer than "
        "the data solves everything at once",
    )
    p.add_argument(
        "--overlap",
        help=f"flow: overlap of consecutive windows (default {OVERLAP_S:g} s); decisions are "
        "kept up to its middle",
    )
    p.add_argument(
        "--solver",
        choices=list(SOLVERS),
        help="flow: min-cost flow backend (default: the first installed of "
        + ", ".join(SOLVERS)
        + "); lp: the LP solver, "
        + " or ".join(LP_SOLVERS)
        + " (default highs)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        choices=[1, 2],
        help="flow: processes solving windows at once; the result is the same (default 2 "
        "on Linux where this process may use two CPUs or more and about 2.5 KiB of memory "
        "per detection is available, else 1)",
    )
    p.add_argument(
        "--sweeps",
        type=int,
        metavar="N",
        help="flow: sweeps over the window grid (default 3). The first runs on the sensors' "
        "own clocks, and the sensors' clock offsets and strength gains are calibrated from "
        "its tracks; each further sweep re-costs every window from the previous sweep's "
        "tracks. On the benchmark hour, one sweep (1: nothing calibrated, no tail "
        "exchanges, no following) took about a third of three sweeps' time with one job, "
        "two sweeps 0.75-0.95 of it (0.6-0.75 with two jobs), for less accuracy "
        "(benchmarks/README.md has each one's)",
    )
    p.add_argument(
        "--clock-memory",
        type=int,
        metavar="N",
        help="flow: vehicles at a sensor over which a clock offset that moves (NTP resets) "
        "is followed as a running median (default 21); 0: one offset per sensor",
    )
    p.add_argument(
        "--no-exchanges",
        action="store_true",
        help="flow: skip the tail exchanges between tracks in the last sweep "
        "(flowtrack.exchanges): 10-18 %% faster on the benchmark hour, less accurate beside "
        "side-by-side traffic",
    )
    p.add_argument(
        "--no-follow",
        action="store_true",
        help="flow: do not predict vehicles slower than 15 m/s from the track of the vehicle "
        "ahead (Newell's car-following model, LinkModel.follow_speed_mps, on by default): "
        "following is more accurate in congestion, on the simulator's stop-and-go and on real "
        "NGSIM traffic, the same in free flow, but the result moves more with the window grid "
        "(benchmarks/README.md)",
    )
    p.add_argument(
        "--no-gains",
        action="store_true",
        help="flow: do not estimate each sensor's strength gain from the first sweep's tracks "
        "(flowtrack.gains, on by default): the signatures then compare less well across "
        "sensors, which costs identity in stop-and-go queues (benchmarks/README.md)",
    )
    p.add_argument(
        "--calibrate-once",
        action="store_true",
        help="flow: estimate the sensors' clocks and gains from the clock sweep's tracks alone, "
        "not again from each later sweep's but the last (recalibrate, on by default): "
        "measuring them again pays where clocks are badly set and costs about a tenth of "
        "the time (benchmarks/README.md)",
    )
    p.add_argument(
        "--motion",
        choices=["cv", "ca"],
        help="km: Kalman motion model, constant velocity or constant acceleration (default "
        "cv); flow and lp tracks are constant-velocity",
    )
    p.add_argument(
        "--plot",
        action="store_true",
        help="also write OUTDIR/time_space.png: the tracks per lane (time s, position m, "
        "colour = speed m/s) over the detections as dots (needs matplotlib); without it, "
        "an OUTDIR/time_space.png of another run is left, with a note on stderr",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=_cmd_solve)

    p = sub.add_parser(
        "compare",
        help="run several methods on one case with truth and print one table",
        description="Run each method on the detections of CASE_DIR (a case folder with its "
        "truth_* tables), score it against the truth (flowtrack evaluate's definitions) and "
        "print one row per method: IDF1, IDP, IDR, track accuracy, identity switches, "
        "fragmentations, false tracks, count error, speed MAE (m/s), build, solve and total "
        "time (s, wall), and peak and base resident memory (MiB) of a fresh process per "
        "method. With -o, also write compare.csv, compare.json, each method's result tables "
        "in OUT/<method>/, time_space_<method>.png and error_view.png.",
    )
    p.add_argument("case_dir", type=Path, metavar="CASE_DIR", help="case folder with truth")
    p.add_argument(
        "--methods",
        default="flow,km",
        help="comma-separated methods, in the table's order (default flow,km; available: "
        + ", ".join(METHODS)
        + ")",
    )
    p.add_argument(
        "--window",
        default=f"{WINDOW_S:g}s",
        help=f"window length for the windowed methods (flow), e.g. 60s or 2min (default "
        f"{WINDOW_S:g} s)",
    )
    p.add_argument("-o", "--output", type=Path, metavar="OUT", help="folder for tables, pictures")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON list")
    p.set_defaults(run=_cmd_compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.run(args)
        sys.stdout.flush()  # inside the try: a reader that left shows up here
        return code
    except (ContractError, BadInput) as exc:
        print(f"flowtrack {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"flowtrack {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERNAL
    except BrokenPipeError:
        # The reader of stdout left (``flowtrack solve ... | head``); the result files are
        # written before anything is printed. Python's flush at exit would fail again and
        # print a traceback: point stdout at devnull (the recipe of Python's `signal` docs).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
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


if __name__ == "__main__":
    raise SystemExit(main())
