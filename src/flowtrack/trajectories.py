"""Vehicle trajectories as sorted arrays: when a vehicle reaches a position, where it is at a time.

A trajectories frame has one row per vehicle and sample: ``vehicle_id`` (any hashable),
``t`` (s), ``x_m`` (front bumper, m, along the road), ``y_m`` (lateral centre, m), ``lane``
(int, 0 = rightmost) and ``speed_mps`` (m/s). :func:`prepare` turns it into
:class:`SortedTrajectories`, on which every query is a vectorised ``searchsorted`` over all
vehicles at once: no loop over vehicles or over vehicle × sensor pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

TRAJECTORY_COLUMNS = ("vehicle_id", "t", "x_m", "y_m", "lane", "speed_mps")


@dataclass(frozen=True)
class SortedTrajectories:
    """Samples sorted by (vehicle, t) as plain arrays.

    ``ids[code]`` is the original ``vehicle_id`` of vehicle ``code``; ``code``, ``t``, ``x``,
    ``y``, ``lane``, ``speed`` are per sample; ``start[code]`` and ``stop[code]`` bound each
    vehicle's samples (``stop`` exclusive).
    """

    ids: np.ndarray
    code: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    lane: np.ndarray
    speed: np.ndarray
    start: np.ndarray
    stop: np.ndarray

    @property
    def n_vehicles(self) -> int:
        return int(self.ids.size)

    def _key(self, values: np.ndarray, codes: np.ndarray, lo: float, width: float) -> np.ndarray:
        return codes * width + (values - lo)

    def at_position(self, codes: np.ndarray, x_m: np.ndarray):
        """When the front bumper of vehicle ``codes[i]`` first reaches ``x_m[i]`` (m).

        Returns
        -------
        t : ndarray of float
            Time (s), linearly interpolated between the two samples around the crossing.
        i0, frac : ndarray
            The sample before the crossing and the fraction of the way to the next one, to
            interpolate other columns (see :meth:`interpolate`).
        valid : ndarray of bool
            False where the vehicle's samples start past ``x_m`` or end before it.
        """
        lo = float(self.x.min()) if self.x.size else 0.0
        width = float(self.x.max() - lo) + 1.0 if self.x.size else 1.0
        key = self._key(self.x, self.code, lo, width)
        return self._crossing(key, self._key(np.asarray(x_m, float), codes, lo, width), codes)

    def at_time(self, codes: np.ndarray, t_s: np.ndarray):
        """Sample index and fraction for vehicle ``codes[i]`` at time ``t_s[i]`` (s).

        Same returns as :meth:`at_position` (``t`` is ``t_s``); ``valid`` is False outside
        the vehicle's sampled time span.
        """
        lo = float(self.t.min()) if self.t.size else 0.0
        width = float(self.t.max() - lo) + 1.0 if self.t.size else 1.0
        key = self._key(self.t, self.code, lo, width)
        query = self._key(np.asarray(t_s, float), codes, lo, width)
        _, i0, frac, valid = self._crossing(key, query, codes)
        # A query exactly at a vehicle's first sample is inside its span.
        first = valid | (query == key[np.minimum(self.start[codes], key.size - 1)])
        i0 = np.where(valid, i0, self.start[codes])
        frac = np.where(valid, frac, 0.0)
        return np.asarray(t_s, float), i0, frac, first

    def _crossing(self, key, query, codes):
        codes = np.asarray(codes)
        if key.size == 0:
            zero = np.zeros(codes.size)
            return zero, zero.astype(np.int64), zero, np.zeros(codes.size, dtype=bool)
        idx = np.searchsorted(key, query, side="left")
        valid = (idx > self.start[codes]) & (idx < self.stop[codes])
        i1 = np.clip(idx, 1, key.size - 1)
        i0 = i1 - 1
        span = key[i1] - key[i0]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(valid & (span > 0), (query - key[i0]) / span, 0.0)
        t = self.t[i0] + frac * (self.t[i1] - self.t[i0])
        return t, i0, frac, valid

    def interpolate(self, column: str, i0: np.ndarray, frac: np.ndarray) -> np.ndarray:
        """Linear interpolation of ``x``, ``y``, ``speed`` or ``t``; ``lane`` takes the nearer
        sample's value."""
        values = getattr(self, column)
        i1 = np.minimum(i0 + 1, values.size - 1)
        if column == "lane":
            return np.where(frac < 0.5, values[i0], values[i1])
        return values[i0] + frac * (values[i1] - values[i0])


def prepare(trajectories: pd.DataFrame) -> SortedTrajectories:
    """Sort a trajectories frame by (vehicle, t) into :class:`SortedTrajectories`.

    Positions are made non-decreasing per vehicle (a running maximum): vehicles do not
    reverse, and measured trajectories jitter backwards by centimetres when stopped.
    """
    missing = [c for c in TRAJECTORY_COLUMNS if c not in trajectories.columns]
    if missing:
        raise ValueError(f"trajectories lack columns {missing}")
    codes, ids = pd.factorize(trajectories["vehicle_id"], sort=True)
    t = trajectories["t"].to_numpy(dtype=float)
    order = np.lexsort((t, codes))
    codes = codes[order].astype(np.int64)
    t = t[order]
    x = trajectories["x_m"].to_numpy(dtype=float)[order]
    if x.size:
        # Running maximum per vehicle: offset each vehicle above the previous one's range.
        lo, span = x.min(), x.max() - x.min() + 1.0
        x = np.maximum.accumulate(x - lo + codes * span) - codes * span + lo
    counts = np.bincount(codes, minlength=len(ids))
    stop = np.cumsum(counts)
    return SortedTrajectories(
        ids=np.asarray(ids),
        code=codes,
        t=t,
        x=x,
        y=trajectories["y_m"].to_numpy(dtype=float)[order],
        lane=trajectories["lane"].to_numpy(dtype=np.int64)[order],
        speed=trajectories["speed_mps"].to_numpy(dtype=float)[order],
        start=stop - counts,
        stop=stop,
    )


def resample(
    trajectories: pd.DataFrame | SortedTrajectories,
    interval_s: float,
    t_from: float = -np.inf,
    t_to: float = np.inf,
) -> pd.DataFrame:
    """Trajectories at the times ``k · interval_s`` (s) within each vehicle's span.

    Positions, lateral positions and speeds are interpolated linearly; ``lane`` is the
    nearer sample's. Only times in ``[t_from, t_to]`` are kept.
    """
    tr = trajectories if isinstance(trajectories, SortedTrajectories) else prepare(trajectories)
    if tr.t.size == 0:
        return pd.DataFrame({c: [] for c in TRAJECTORY_COLUMNS})
    t_first = np.maximum(tr.t[tr.start], t_from)
    t_last = np.minimum(tr.t[tr.stop - 1], t_to)
    k0 = np.ceil(t_first / interval_s - 1e-9).astype(np.int64)
    k1 = np.floor(t_last / interval_s + 1e-9).astype(np.int64)
    n = np.maximum(k1 - k0 + 1, 0)
    codes = np.repeat(np.arange(tr.n_vehicles), n)
    k = np.repeat(k0, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    times = k * interval_s
    _, i0, frac, valid = tr.at_time(codes, times)
    # Grid times a hair past a vehicle's last sample (rounding) take that sample.
    frac = np.where(valid, frac, 0.0)
    i0 = np.where(valid, i0, np.maximum(tr.stop[codes] - 1, tr.start[codes]))
    return pd.DataFrame(
        {
            "vehicle_id": tr.ids[codes],
            "t": times,
            "x_m": tr.interpolate("x", i0, frac),
            "y_m": tr.interpolate("y", i0, frac),
            "lane": tr.interpolate("lane", i0, frac).astype(np.int32),
            "speed_mps": tr.interpolate("speed", i0, frac),
        }
    )
