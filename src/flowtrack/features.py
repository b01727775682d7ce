"""Per-detection quantities every tracker needs, derived once from detections and a layout.

:func:`detection_features` turns the contract's detections into a frame of plain numeric
columns (sensor index, position, line, occupancy, log-strength, apparent lane), and
:func:`local_speed` estimates the traffic speed around each detection from the occupancy of
its neighbours at the same sensor, the prior the trackers use before they know any track.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack._arrays import running_median
from flowtrack.layout import Layout

EFFECTIVE_LENGTH_M = 6.5
"""Default magnetic length of a typical car, metres: body (~4.5 m) plus the ~0.5 m before the
front bumper and ~1.5 m after the rear bumper over which the field is above threshold, so that
occupancy ≈ effective length / speed (../shared/docs/sensing.md)."""

MIN_OCCUPANCY_S = 1e-3
"""Floor for occupancy durations (s) so that logs and speed estimates stay finite."""

FEATURE_COLUMNS = (
    "sensor",
    "x_m",
    "line",
    "t_on",
    "t_off",
    "occupancy_s",
    "log_strength",
    "side",
    "lane",
    "occupancy_speed_mps",
)


def detection_features(
    detections: pd.DataFrame, layout: Layout, effective_length_m: float = EFFECTIVE_LENGTH_M
) -> pd.DataFrame:
    """Numeric features of each detection, in the input's row order.

    Parameters
    ----------
    detections : DataFrame
        The contract's detections (``sensor_id, t_on, t_off, strength_nT, side``), as
        returned by :func:`flowtrack.io.read_detections`.
    layout : Layout
        The sensor geometry; every ``sensor_id`` must be in it.
    effective_length_m : float
        Magnetic length (m) assumed when turning an occupancy into a speed.

    Returns
    -------
    DataFrame
        ``sensor`` (layout row, int32), ``x_m`` (m), ``line`` (int32), ``t_on``, ``t_off`` (s),
        ``occupancy_s`` (t_off − t_on, floored at 1 ms), ``log_strength`` (log of nT, floored
        at 1 nT), ``side`` (int8), ``lane`` (apparent lane from line and side, see
        :meth:`Layout.apparent_lane`) and ``occupancy_speed_mps`` (effective length /
        occupancy, m/s).
    """
    sensor = layout.index_of(detections["sensor_id"].to_numpy())
    if (sensor < 0).any():
        unknown = detections["sensor_id"].to_numpy()[sensor < 0][0]
        raise ValueError(f"sensor {unknown!r} is not in the layout")
    t_on = detections["t_on"].to_numpy(dtype=float)
    t_off = detections["t_off"].to_numpy(dtype=float)
    occupancy = np.maximum(t_off - t_on, MIN_OCCUPANCY_S)
    side = detections["side"].to_numpy(dtype=np.int8)
    return pd.DataFrame(
        {
            "sensor": sensor.astype(np.int32),
            "x_m": layout.x_m[sensor],
            "line": layout.line[sensor],
            "t_on": t_on,
            "t_off": t_off,
            "occupancy_s": occupancy,
            "log_strength": np.log(np.maximum(detections["strength_nT"].to_numpy(float), 1.0)),
            "side": side,
            "lane": layout.apparent_lane(sensor, side),
            "occupancy_speed_mps": effective_length_m / occupancy,
        },
        index=detections.index,
    )


def local_speed(
    features: pd.DataFrame,
    neighbours: int = 9,
    v_min_mps: float = 0.3,
    v_max_mps: float = 45.0,
) -> np.ndarray:
    """Traffic speed around each detection, m/s: a running median of occupancy speeds.

    For each detection, the median of ``occupancy_speed_mps`` over the ``neighbours``
    detections nearest in time at the same sensor and with the same apparent lane (itself
    included), clipped to ``[v_min_mps, v_max_mps]``.

    Notes
    -----
    Occupancy speed assumes every vehicle has the same magnetic length, so a truck reads 2–3×
    too fast; the median keeps a minority of trucks from moving the estimate. Timing
    quantisation makes a single occupancy noisy at high speed (a 66 ms sampling period is
    ±10 % of a car's 0.26 s occupancy at 25 m/s); the median over 9 detections divides that
    by about 2.5. In stop-and-go traffic the estimate lags the waves by about
    ``neighbours / 2`` headways.
    """
    if features.empty:
        return np.zeros(0)
    order = np.lexsort(
        (features["t_on"].to_numpy(), features["lane"].to_numpy(), features["sensor"].to_numpy())
    )
    speeds = features["occupancy_speed_mps"].to_numpy(dtype=float)[order]
    group = (
        features["sensor"].to_numpy()[order].astype(np.int64) * 64
        + features["lane"].to_numpy()[order]
    )
    median = running_median(speeds, group, neighbours)
    out = np.empty_like(median)
    out[order] = median
    return np.clip(out, v_min_mps, v_max_mps)
