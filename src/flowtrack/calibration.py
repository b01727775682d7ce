"""Sensor calibration from a first tracking pass: clock offsets and strength gains together.

Every tracker that calibrates its sensors does it the same way: a first pass on the raw
detections gives tracks, the tracks give each sensor's clock offset (:mod:`flowtrack.clocks`)
and strength gain (:mod:`flowtrack.gains`), and the later passes read the features with both
removed. :func:`calibrate` is that step, so that the trackers share it. The flow trackers
take it again from each later pass's tracks but the last (``recalibrate``), always from the
raw features: an estimate is never stacked on another.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from flowtrack import clocks, gains


class Calibration(NamedTuple):
    """What :func:`calibrate` estimated, and the features corrected by it."""

    detection_offsets: np.ndarray
    """The clock offset removed from each detection's times, s (n_detections,)."""
    clock_offsets: np.ndarray
    """Each sensor's clock offset, s (n_sensors,; :func:`flowtrack.clocks.sensor_offsets`)."""
    sensor_gains: np.ndarray
    """Each sensor's log strength gain, dimensionless (n_sensors,)."""
    features: pd.DataFrame
    """The features with times and log strengths corrected."""


def calibrate(
    features: pd.DataFrame,
    labels: np.ndarray | None,
    n_sensors: int,
    clock_memory: int | None = clocks.MEMORY,
    strength_gains: bool = True,
) -> Calibration:
    """Estimate the sensors' clock offsets and strength gains from tracks and remove them.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the raw detections.
    labels : int array (n_detections,) or None
        Track of each detection (−1 for none), a first pass's chains (satellites excluded);
        None estimates nothing (zero offsets and gains, the features as they are).
    n_sensors : int
        Sensors in the layout.
    clock_memory : int or None
        :func:`flowtrack.clocks.estimate_offsets` ``memory`` (vehicles over which a moving
        offset is followed; None: one offset per sensor).
    strength_gains : bool
        Estimate the gains too; False leaves them 0.

    Returns
    -------
    Calibration
    """
    offsets = np.zeros(len(features))
    sensor_gains = np.zeros(int(n_sensors))
    if labels is not None:
        offsets = clocks.estimate_offsets(features, labels, n_sensors, clock_memory)
        if strength_gains:
            sensor_gains = gains.estimate_gains(features, labels, n_sensors)
    corrected = gains.corrected_features(clocks.corrected_features(features, offsets), sensor_gains)
    return Calibration(
        offsets, clocks.sensor_offsets(features, offsets, n_sensors), sensor_gains, corrected
    )
