"""Accuracy sweep: flow against KM as one factor at a time moves away from the defaults.

Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_sweep.py                 # ~10 min
    PYTHONPATH=src nice python benchmarks/bench_sweep.py --methods flow,km,lp

Base case: the simulator's ``free`` scenario (1,500 veh/h/lane) on the paper's road (1.64 km,
two lanes, sensors every 15 m on three lines) with the default faults, 3 minutes, seeds 1–2.
Factors (:data:`FACTORS`, each a list of levels; the simulator's config keys, see
``flowtrack simulate --print-config``):

- traffic density: scenario ``free`` → ``dense`` (1,900 veh/h/lane, at capacity) →
  ``stopgo`` (recurring lane closure);
- miss rate (``sensing.miss_rate``), 0–15 %;
- false events per sensor-hour (``sensing.false_rate_per_h``);
- clock-offset spread (``sensing.clock_sd_s``), 0–200 ms;
- sensor spacing (``layout.spacing_m``), 8–15 m;
- heavy-vehicle share (``traffic.classes``: buses and trucks, 1:2, in place of cars).

Methods come from ``--methods`` (default ``flow,km``); names the solve registry does not know
are skipped with a message. Cases are simulated once into ``$FLOWTRACK_BENCH_CACHE`` (default
/tmp/flowtrack-bench). Prints every run and the mean IDF1 per level, plots IDF1 against each
factor (one panel per factor) to ``benchmarks/results/bench_sweep.png`` and writes
``benchmarks/results/bench_sweep.json``. Measures, never asserts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from _cases import PAPER_ROAD, simulated_case
from _results import RESULTS_DIR, command, machine, save_figure, write_json
from _scoring import COLUMNS, identity_error_ratio, known_methods, print_table, score_case

VAN_SHARE = 0.08
"""The default van share, kept while the heavy share moves (cars take the rest)."""


def _heavy(share: float) -> dict:
    return {
        "traffic": {
            "classes": {
                "car": {"share": 1.0 - VAN_SHARE - share},
                "van": {"share": VAN_SHARE},
                "bus": {"share": share / 3.0},
                "truck": {"share": 2.0 * share / 3.0},
            }
        }
    }


FACTORS = {
    "density": {
        "label": "traffic (scenario)",
        "levels": ["free", "dense", "stopgo"],
        "default": "free",
        "settings": lambda v: {"scenario": v},
    },
    "miss_rate": {
        "label": "miss rate",
        "levels": [0.0, 0.01, 0.05, 0.10, 0.15],
        "default": 0.01,
        "settings": lambda v: {"sensing": {"miss_rate": v}},
    },
    "false_rate": {
        "label": "false events per sensor-hour",
        "levels": [0.0, 0.5, 2.0, 10.0, 30.0],
        "default": 0.5,
        "settings": lambda v: {"sensing": {"false_rate_per_h": v}},
    },
    "clock_sd": {
        "label": "clock-offset spread (s)",
        "levels": [0.0, 0.01, 0.05, 0.1, 0.2],
        "default": 0.01,
        "settings": lambda v: {"sensing": {"clock_sd_s": v}},
    },
    "spacing": {
        "label": "sensor spacing (m)",
        "levels": [8.0, 10.0, 12.0, 15.0],
        "default": 15.0,
        "settings": lambda v: {"layout": {"spacing_m": v}},
    },
    "heavy_share": {
        "label": "heavy-vehicle share (bus + truck)",
        "levels": [0.0, 0.12, 0.25, 0.4],
        "default": 0.12,
        "settings": _heavy,
    },
}
"""Factor name → axis label, levels, the default level and the simulator settings of a level."""


def _level_name(factor: str, value) -> str:
    return "base" if value == FACTORS[factor]["default"] else f"{factor}={value}"


def plot(mean: pd.DataFrame, path: Path) -> None:
    """IDF1 against each factor, one panel per factor, a line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factors = list(dict.fromkeys(mean["factor"]))
    ncols = min(3, len(factors))
    nrows = -(-len(factors) // ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(4.4 * ncols, 3.8 * nrows), squeeze=False, constrained_layout=True
    )
    for ax in axes.flat[len(factors) :]:
        ax.set_visible(False)
    for ax, factor in zip(axes.flat, factors, strict=False):
        spec = FACTORS[factor]
        part = mean[mean["factor"] == factor]
        categorical = isinstance(spec["levels"][0], str)
        for method, rows in part.groupby("method", sort=False):
            # rows come in the order of the levels
            x = range(len(rows)) if categorical else rows["level"].astype(float)
            ax.plot(x, rows["idf1"], marker="o", label=method)
        if categorical:
            ax.set_xticks(range(len(spec["levels"])), spec["levels"])
        ax.axvline(
            spec["levels"].index(spec["default"]) if categorical else spec["default"],
            color="grey",
            lw=0.8,
            ls=":",
        )
        ax.set_xlabel(spec["label"])
        ax.set_ylabel("IDF1")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(title="method")
    fig.suptitle("IDF1 against one factor at a time (dotted: default; mean over seeds)")
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--methods", default="flow,km", help="comma-separated method names")
    parser.add_argument("--seeds", default="1,2", help="comma-separated simulator seeds")
    parser.add_argument("--duration", type=float, default=180.0, help="seconds per case")
    parser.add_argument(
        "--factors", default=",".join(FACTORS), help=f"comma list of {', '.join(FACTORS)}"
    )
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_sweep.json")
    args = parser.parse_args(argv)
    methods = known_methods(args.methods)
    seeds = [int(s) for s in args.seeds.split(",")]
    factors = [f for f in args.factors.split(",") if f]

    scored: dict[tuple, dict] = {}  # the base case appears once per factor: score it once
    rows = []
    for factor in factors:
        spec = FACTORS[factor]
        for value in spec["levels"]:
            for seed in seeds:
                name = f"sweep-{_level_name(factor, value)}-{args.duration:g}s-seed{seed}"
                folder = simulated_case(
                    name,
                    duration_s=args.duration,
                    seed=seed,
                    **PAPER_ROAD,
                    **spec["settings"](value),
                )
                for method in methods:
                    if (name, method) not in scored:
                        scored[name, method] = score_case(folder, method)
                    row = {"factor": factor, "level": value, "seed": seed, "case": name}
                    rows.append({**row, **scored[name, method]})
                    print(", ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)

    runs = pd.DataFrame(rows)
    mean = runs.groupby(["factor", "level", "method"], sort=False)[COLUMNS].mean().reset_index()
    print("\nMean over seeds")
    print_table(mean.set_index(["factor", "level", "method"]))
    levels = pd.MultiIndex.from_frame(mean[["factor", "level"]].drop_duplicates())
    idf1 = mean.pivot_table(index=["factor", "level"], columns="method", values="idf1")
    idf1 = idf1.reindex(levels)
    ratio = identity_error_ratio(mean, ["factor", "level"])
    print("\nIDF1 per level, and flow's identity errors as a fraction of KM's")
    print_table(idf1.join(ratio))
    plot(mean, args.out.with_suffix(".png"))
    payload = {
        "benchmark": "bench_sweep: IDF1 of each method as one simulator factor moves",
        "command": command("bench_sweep.py", argv),
        "machine": machine(),
        "road": PAPER_ROAD,
        "base": "scenario free, default faults",
        "duration_s": args.duration,
        "seeds": seeds,
        "factors": {
            f: {"label": FACTORS[f]["label"], "levels": FACTORS[f]["levels"]} for f in factors
        },
        "mean": mean.to_dict(orient="records"),
        "runs": rows,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
