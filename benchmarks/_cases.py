"""Simulated cases for the benchmarks, generated once and cached outside the repository."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

CACHE = Path(os.environ.get("FLOWTRACK_BENCH_CACHE", "/tmp/flowtrack-bench"))
"""Where generated cases are kept (never in the repository); ``$FLOWTRACK_BENCH_CACHE``."""

PAPER_ROAD = {"road": {"length_m": 1640.0, "n_lanes": 2}}
"""The paper's road test: 1.64 km of two lanes, sensors every 15 m on three lines."""


def simulated_case(name: str, cache: Path = CACHE, **settings) -> Path:
    """Folder of the case ``name`` simulated with ``settings`` (``flowtrack.simulate``),
    written on first use and reused afterwards.

    A case already in the cache is used as it is, so a changed simulator needs a fresh
    cache (delete the folder).
    """
    folder = Path(cache) / name
    if (folder / "detections.csv").exists():
        return folder
    try:
        from flowtrack.simulate import simulate
    except ImportError as exc:
        raise SystemExit(
            f"case {name!r} is not in {cache} and flowtrack.simulate is not importable; "
            f"generate it with `flowtrack simulate -o {folder} ...` ({settings})"
        ) from exc
    simulate(**settings).write(folder)
    return folder


def paper_case(scenario: str, seed: int, duration_s: float, cache: Path = CACHE) -> Path:
    """Folder of the simulator's ``scenario`` on the paper's road (:data:`PAPER_ROAD`) for
    ``duration_s`` seconds with ``seed``, default faults: the accuracy benchmarks' cases."""
    name = f"{scenario}-{duration_s:g}s-seed{seed}-paper"
    settings = {"scenario": scenario, "duration_s": duration_s, "seed": seed, **PAPER_ROAD}
    return simulated_case(name, cache, **settings)


def truth_labels(detections: pd.DataFrame, truth_detections: pd.DataFrame):
    """Each detection's truth vehicle (``vehicle_id``, object array) and truth label: the
    vehicle's number for detections of kind ``vehicle``, −1 for every other (false, split
    parts, merged and far-lane readings), as a tracker's chains would hold them."""
    kind = detections[["det_id"]].merge(truth_detections, on="det_id", how="left")
    codes = pd.factorize(kind["vehicle_id"])[0]
    return kind["vehicle_id"].to_numpy(), np.where(kind["kind"].to_numpy() == "vehicle", codes, -1)
