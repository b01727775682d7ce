"""An independent traffic source: SUMO's own car-following and lane changing on the paper's
road, written as FCD and fed through the same sensor model (``flowtrack simulate
--trajectories``), flow against KM.

Needs the optional extra ``sumo`` (``pip install -e ".[sumo]"``: the ``eclipse-sumo`` wheel
ships the ``netconvert`` and ``sumo`` binaries and runs offline); without it the script says
so and exits 0. Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_sumo.py                # ~1 min
    PYTHONPATH=src nice python benchmarks/bench_sumo.py --scenarios free --seeds 1

The network (plain XML through ``netconvert``): an entry edge of 200 m, the measured road of
1,640 m with two 3.2 m lanes (SUMO's default width), an exit edge of 200 m; FCD at 0.1 s is
kept on the measured road only (``--fcd-output.filter-edges.input-file``) after a 120 s
warm-up, with ``posLat`` so that the sensors see lane changes as lateral motion. Traffic
(:data:`SCENARIOS`): 80 % cars, 8 % vans, 12 % trucks and buses (the simulator's default
mix), SUMO's default Krauss drivers and LC2013 lane changes lasting 4 s
(``--lanechange.duration``):

- ``free``: 1,500 veh/h/lane;
- ``signal``: the same demand and a traffic signal at ¾ of the road, red for 35 s of every
  120 s (less capacity than demand): queues of up to ~400 m that stop and restart, about
  12 % of the samples below 5 m/s. (A one-lane stretch gave no queue: SUMO holds back the
  vehicles it cannot insert, so the road downstream of the entrance never jams.)

The SUMO run and the sensor model use ``--seeds`` (default 1,2). Everything generated goes to
``$FLOWTRACK_BENCH_CACHE`` (default /tmp/flowtrack-bench)/sumo, never into the repository.
Prints every run, the mean per scenario and flow's identity errors as a fraction of KM's;
writes ``benchmarks/results/bench_sumo.json``. Measures, never asserts.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
from _cases import CACHE, simulated_case
from _results import RESULTS_DIR, command, machine, write_json
from _scoring import known_methods, score_case, summarise

ENTRY_M, ROAD_M, EXIT_M = 200.0, 1640.0, 200.0
"""Edge lengths, m: vehicles reach the measured road already moving and leave it freely."""

LANE_WIDTH_M = 3.2
"""SUMO's default lane width, m."""

WARMUP_S = 120.0
"""Simulated before the FCD starts, s, so that the road is filled."""

STEP_S = 0.1
"""SUMO's step and the FCD interval, s."""

SCENARIOS = {
    "free": {"demand_veh_h_lane": 1500.0, "signal": None},
    "signal": {"demand_veh_h_lane": 1500.0, "signal": (0.75 * ROAD_M, 82.0, 3.0, 35.0)},
}
"""Scenario → demand and the traffic signal (position along the road m; green, yellow, red
s) or None."""


VTYPES = {
    # id: (share, length m, max speed m/s, accel m/s², decel m/s², SUMO vClass)
    "car": (0.80, 4.5, 32.0, 2.6, 4.5, "passenger"),
    "van": (0.08, 5.6, 30.0, 2.0, 4.0, "delivery"),
    "bus": (0.04, 12.0, 27.0, 1.2, 4.0, "bus"),
    "truck": (0.08, 15.0, 25.0, 1.0, 4.0, "truck"),
}
"""SUMO vehicle types named so that :func:`flowtrack.external.read_sumo_fcd` maps them to
the simulator's classes; shares as the simulator's default mix."""


def sumo_binaries() -> dict | None:
    """Paths of ``netconvert`` and ``sumo`` (from the ``eclipse-sumo`` wheel or PATH)."""
    try:
        import sumo

        bins = Path(sumo.SUMO_HOME) / "bin"
        found = {b: bins / b for b in ("netconvert", "sumo") if (bins / b).exists()}
    except ImportError:
        found = {}
    for b in ("netconvert", "sumo"):
        if b not in found and shutil.which(b):
            found[b] = Path(shutil.which(b))
    return found if len(found) == 2 else None


def _network(signal) -> tuple[str, str, str | None, list[str]]:
    """Plain-XML nodes, edges and signal program of the road, and its edge ids."""
    xs = [0.0, ENTRY_M]
    edges = ["entry"]
    if signal is None:
        edges.append("road")
    else:
        xs.append(ENTRY_M + signal[0])
        edges += ["road_a", "road_b"]
    xs += [ENTRY_M + ROAD_M, ENTRY_M + ROAD_M + EXIT_M]
    edges.append("exit")
    lit = signal is not None
    nodes = "\n".join(
        f'  <node id="n{i}" x="{x:.1f}" y="0.0"'
        + (' type="traffic_light"' if lit and i == 2 else "")
        + "/>"
        for i, x in enumerate(xs)
    )
    body = "\n".join(
        f'  <edge id="{name}" from="n{i}" to="n{i + 1}" numLanes="2" speed="33.3"'
        f' width="{LANE_WIDTH_M}"/>'
        for i, name in enumerate(edges)
    )
    program = None
    if lit:
        green, yellow, red = signal[1:]
        program = (
            '<tlLogics>\n  <tlLogic id="n2" type="static" programID="0" offset="0">\n'
            f'    <phase duration="{green:g}" state="GG"/>\n'
            f'    <phase duration="{yellow:g}" state="yy"/>\n'
            f'    <phase duration="{red:g}" state="rr"/>\n'
            "  </tlLogic>\n</tlLogics>\n"
        )
    return f"<nodes>\n{nodes}\n</nodes>\n", f"<edges>\n{body}\n</edges>\n", program, edges


def _routes(edge_ids: list[str], demand_veh_h_lane: float, end_s: float) -> str:
    types = "\n".join(
        f'  <vType id="{name}" vClass="{cls}" length="{length}" maxSpeed="{vmax}"'
        f' accel="{accel}" decel="{decel}" speedDev="0.1"/>'
        for name, (_, length, vmax, accel, decel, cls) in VTYPES.items()
    )
    route = f'  <route id="main" edges="{" ".join(edge_ids)}"/>'
    flows = "\n".join(
        f'  <flow id="f_{name}" type="{name}" route="main" begin="0" end="{end_s:g}"'
        f' vehsPerHour="{share * 2 * demand_veh_h_lane:.1f}" departLane="best"'
        f' departSpeed="max" departPos="base"/>'
        for name, (share, *_rest) in VTYPES.items()
    )
    return f"<routes>\n{types}\n{route}\n{flows}\n</routes>\n"


def fcd(scenario: str, seed: int, duration_s: float, bins: dict, cache: Path) -> Path:
    """Run SUMO for ``scenario`` and return its FCD file (cached)."""
    folder = cache / "sumo" / f"{scenario}-{duration_s:g}s-seed{seed}"
    out = folder / "fcd.xml.gz"
    if out.exists():
        return out
    folder.mkdir(parents=True, exist_ok=True)
    spec = SCENARIOS[scenario]
    nodes, edges, program, edge_ids = _network(spec["signal"])
    (folder / "road.nod.xml").write_text(nodes)
    (folder / "road.edg.xml").write_text(edges)
    netconvert = [bins["netconvert"], "-n", "road.nod.xml", "-e", "road.edg.xml"]
    if program:
        (folder / "road.tll.xml").write_text(program)
        netconvert += ["--tllogic-files", "road.tll.xml"]
    end = WARMUP_S + duration_s
    (folder / "road.rou.xml").write_text(_routes(edge_ids, spec["demand_veh_h_lane"], end))
    measured = [e for e in edge_ids if e.startswith("road")]
    (folder / "measured.txt").write_text("".join(f"edge:{e}\n" for e in measured))
    run = {"check": True, "cwd": folder, "capture_output": True, "text": True}
    subprocess.run([*netconvert, "-o", "road.net.xml"], **run)
    partial = folder / "fcd.partial.xml.gz"
    subprocess.run(
        [
            bins["sumo"],
            *("-n", "road.net.xml", "-r", "road.rou.xml"),
            *("--step-length", f"{STEP_S:g}", "--end", f"{end:g}", "--seed", str(seed)),
            *("--lanechange.duration", "4", "--device.fcd.begin", f"{WARMUP_S:g}"),
            *("--fcd-output", partial.name, "--fcd-output.filter-edges.input-file", "measured.txt"),
            *("--fcd-output.attributes", "id,x,speed,lane,type,posLat"),
            *("--no-step-log", "--no-warnings", "--duration-log.disable"),
        ],
        **run,
    )
    partial.replace(out)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--methods", default="flow,km", help="comma-separated method names")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma list")
    parser.add_argument("--seeds", default="1,2", help="comma-separated seeds")
    parser.add_argument("--duration", type=float, default=300.0, help="recorded seconds")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_sumo.json")
    args = parser.parse_args(argv)
    bins = sumo_binaries()
    if bins is None:
        print('skipped: SUMO not found (pip install -e ".[sumo]" installs eclipse-sumo)')
        return 0
    methods = known_methods(args.methods)
    seeds = [int(s) for s in args.seeds.split(",")]

    rows = []
    for scenario in args.scenarios.split(","):
        for seed in seeds:
            trajectories = fcd(scenario, seed, args.duration, bins, CACHE)
            folder = simulated_case(
                f"sumo-{scenario}-{args.duration:g}s-seed{seed}",
                trajectories=str(trajectories),
                road={"lane_width_m": LANE_WIDTH_M},
                seed=seed,
            )
            for method in methods:
                rows.append({"scenario": scenario, "seed": seed, **score_case(folder, method)})
                print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    summary = summarise(pd.DataFrame(rows), ["scenario"])
    payload = {
        "benchmark": "bench_sumo: flow vs KM on SUMO trajectories through the sensor model",
        "command": command("bench_sumo.py", argv),
        "machine": machine(),
        "sumo": subprocess.run(
            [bins["sumo"], "--version"], capture_output=True, text=True
        ).stdout.splitlines()[0],
        "road_m": ROAD_M,
        "duration_s": args.duration,
        "seeds": seeds,
        "scenarios": {s: SCENARIOS[s] for s in args.scenarios.split(",")},
        **summary,
        "runs": rows,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
