"""Shared builders for hand-made cases in the data contract."""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack import io


def make_truth(
    vehicles: dict[str, list[str]], false: list[str] = (), trajectories=None
) -> io.Truth:
    """Truth with ``vehicles`` (vehicle id → its det ids, kind ``vehicle``) and ``false`` det ids.

    Detection rows are in the order given: each vehicle's detections, then the false ones.
    """
    rows = [(d, v, "vehicle") for v, dets in vehicles.items() for d in dets]
    rows += [(d, "", "false") for d in false]
    detections = pd.DataFrame(rows, columns=["det_id", "vehicle_id", "kind"])
    table = pd.DataFrame(
        {
            "vehicle_id": list(vehicles),
            "vtype": "car",
            "length_m": 4.5,
            "n_det": [len(d) for d in vehicles.values()],
        }
    )
    return io.Truth(detections, table, trajectories)


def make_result(truth: io.Truth, tracks: dict[str, list[str]], trajectories=None) -> io.Result:
    """Result whose tracks hold the given det ids; every other detection is judged false."""
    track_of = {d: k for k, dets in tracks.items() for d in dets}
    det_ids = truth.detections["det_id"]
    assignments = pd.DataFrame(
        {"det_id": det_ids, "track_id": [track_of.get(d, "") for d in det_ids]}
    )
    table = pd.DataFrame(
        {
            "track_id": list(tracks),
            "t_start": 0.0,
            "t_end": 1.0,
            "x_start_m": 0.0,
            "x_end_m": 1.0,
            "n_detections": [len(d) for d in tracks.values()],
            "mean_speed_mps": 10.0,
            "lane_changes": 0,
        },
        columns=io.RESULT_COLUMNS["tracks"],
    )
    if trajectories is None:
        trajectories = pd.DataFrame(
            {
                "track_id": pd.Series(dtype=object),
                "t": pd.Series(dtype=float),
                "x_m": pd.Series(dtype=float),
                "lane": pd.Series(dtype=np.int32),
                "speed_mps": pd.Series(dtype=float),
            }
        )
    return io.Result(assignments, table, trajectories)
