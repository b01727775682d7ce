"""Road geometry derived from a sensor layout: lane lines, lanes and each lane's sensor sequence.

Conventions (the data contract): ``x_m`` runs along the road in the direction of travel,
``y_m`` is lateral and positive to the LEFT. Lane lines are counted from the right, line 0
being the right edge; lane ``k`` lies between lines ``k`` and ``k + 1``. A detection's ``side``
is +1 when the vehicle passed on the sensor's left, −1 on its right, so a vehicle in lane ``k``
is seen with ``side = +1`` by line ``k`` and ``side = −1`` by line ``k + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

LINE_TOLERANCE_M = 0.5
"""Sensors closer than this laterally (metres) are on one lane line."""


def line_bounds_lane(line, lane) -> np.ndarray:
    """Whether lane line ``line`` bounds lane ``lane`` (it is line ``lane`` or ``lane + 1``);
    the arrays broadcast."""
    line, lane = np.asarray(line), np.asarray(lane)
    return (line == lane) | (line == lane + 1)


def assign_lines(y_m: np.ndarray, tolerance_m: float = LINE_TOLERANCE_M) -> np.ndarray:
    """Lane-line index of each sensor from its lateral position.

    Parameters
    ----------
    y_m : array of float
        Lateral positions in metres, positive to the left.
    tolerance_m : float
        Sorted neighbours closer than this (metres) fall on the same line.

    Returns
    -------
    ndarray of int32
        0 for the rightmost line, counting leftwards.

    Notes
    -----
    Clustering is single-linkage on the sorted positions, so a chain of sensors each within
    ``tolerance_m`` of the next is one line even if its ends are further apart.
    """
    y = np.asarray(y_m, dtype=float)
    if y.size == 0:
        return np.zeros(0, dtype=np.int32)
    order = np.argsort(y, kind="stable")
    new_line = np.diff(y[order]) > tolerance_m
    line_sorted = np.concatenate([[0], np.cumsum(new_line)]).astype(np.int32)
    line = np.empty_like(line_sorted)
    line[order] = line_sorted
    return line


@dataclass(frozen=True)
class Layout:
    """Sensor geometry as plain arrays, indexed by sensor position in the layout table.

    Build it with :meth:`from_frame`. Attributes:

    - ``sensor_id`` (str), ``x_m``, ``y_m`` (metres), ``line`` (int, 0 = right edge);
    - ``n_lines`` and ``n_lanes = n_lines - 1``;
    - ``line_y_m``: mean lateral position of each line, metres.
    """

    sensor_id: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    line: np.ndarray
    line_y_m: np.ndarray

    @classmethod
    def from_frame(cls, sensors: pd.DataFrame) -> Layout:
        """Geometry from a sensors frame with ``sensor_id, x_m, y_m`` and optionally ``line``."""
        y = sensors["y_m"].to_numpy(dtype=float)
        if "line" in sensors.columns:
            line = sensors["line"].to_numpy(dtype=np.int32)
        else:
            line = assign_lines(y)
        n_lines = int(line.max()) + 1 if line.size else 0
        line_y = np.array([y[line == j].mean() for j in range(n_lines)], dtype=float)
        return cls(
            sensor_id=sensors["sensor_id"].to_numpy(dtype=object),
            x_m=sensors["x_m"].to_numpy(dtype=float),
            y_m=y,
            line=line,
            line_y_m=line_y,
        )

    @property
    def n_sensors(self) -> int:
        return int(self.sensor_id.size)

    @property
    def n_lines(self) -> int:
        return int(self.line_y_m.size)

    @property
    def n_lanes(self) -> int:
        return max(self.n_lines - 1, 0)

    def index_of(self, sensor_ids) -> np.ndarray:
        """Layout row of each sensor id (int64); −1 where the id is unknown."""
        return pd.Index(self.sensor_id).get_indexer(pd.Index(np.asarray(sensor_ids, dtype=object)))

    def apparent_lane(self, sensor: np.ndarray, side: np.ndarray) -> np.ndarray:
        """Lane a detection points to from its sensor's line and its ``side``.

        ``side = +1`` → lane ``line``, ``side = −1`` → lane ``line − 1``. Edge lines have one
        lane only, and ``side = 0`` on an inner line is resolved to the lane on the left; the
        result is clipped to ``[0, n_lanes − 1]``. Use :meth:`lane_candidates` where the
        ambiguity matters.
        """
        line = self.line[np.asarray(sensor)]
        lane = line - (np.asarray(side) < 0)
        return np.clip(lane, 0, max(self.n_lanes - 1, 0)).astype(np.int32)

    def lane_candidates(self, sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lanes to the right and to the left of each sensor's line (−1 where off the road)."""
        line = self.line[np.asarray(sensor)]
        right = np.where(line >= 1, line - 1, -1)
        left = np.where(line <= self.n_lanes - 1, line, -1)
        return right.astype(np.int32), left.astype(np.int32)

    def lane_sensors(self, lane: int) -> np.ndarray:
        """Sensors bounding ``lane`` (lines ``lane`` and ``lane + 1``), ordered by (x, line).

        This is the sequence a vehicle keeping to that lane passes, whatever the stagger
        between the two lines.
        """
        members = np.flatnonzero(line_bounds_lane(self.line, lane))
        order = np.lexsort((self.line[members], self.x_m[members]))
        return members[order]

    def lane_centre_y_m(self) -> np.ndarray:
        """Lateral position of each lane's centre, metres."""
        return 0.5 * (self.line_y_m[:-1] + self.line_y_m[1:])
