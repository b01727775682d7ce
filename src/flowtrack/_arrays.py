"""Small NumPy helpers shared by several modules."""

from __future__ import annotations

import bottleneck
import numpy as np


def ragged_arange(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Runs of consecutive integers, ``concatenate([arange(s, s + c) for s, c in zip(starts,
    counts)])`` without the loop."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) - np.repeat(offsets - starts, counts)


def searchsorted_unordered(sorted_keys, queries, side="left", order=None) -> np.ndarray:
    """``np.searchsorted(sorted_keys, queries, side)`` for queries in any order, searched in
    the order ``order`` (default: sorted): the binary searches then walk the keys forwards,
    several times faster on large unordered queries."""
    order = np.argsort(queries, kind="stable") if order is None else order
    out = np.empty(np.shape(queries), dtype=np.int64)
    out[order] = np.searchsorted(sorted_keys, queries[order], side=side)
    return out


def searchsorted_many(sorted_keys: np.ndarray, low: np.ndarray, high: np.ndarray):
    """``searchsorted(sorted_keys, low, "left")`` and ``searchsorted(sorted_keys, high,
    "right")`` for query bounds in any order, both searched in the order of ``low``, which
    suits bounds ``low ≤ high`` that are ordered alike."""
    order = np.argsort(low, kind="stable")
    first = searchsorted_unordered(sorted_keys, low, "left", order)
    return first, searchsorted_unordered(sorted_keys, high, "right", order)


def names_at(names: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``names[index]`` as objects, ``""`` where ``index`` is negative; ``names`` may be
    empty (no track, no truth vehicle), which a masked ``np.where`` cannot index."""
    out = np.full(np.shape(index), "", dtype=object)
    out[index >= 0] = names[index[index >= 0]]
    return out


def running_median(values: np.ndarray, by: np.ndarray, window: int) -> np.ndarray:
    """Centred running median over ``window`` values (fewer at the ends; NaNs do not count)
    within each run of equal ``by``: a pandas groupby-rolling median's values,
    ``rolling(window, center=True, min_periods=1)``, over runs laid out one after another."""
    if by.size == 0:
        return np.zeros(0)
    # One pass over every run laid out ``window`` NaNs apart, so that no window spans two,
    # without a groupby's overhead per run. bottleneck's window trails its index: a centred
    # window ends half a window later, which the NaNs after the last run hold. 4-5x faster
    # than pandas' rolling median, value for value the same.
    run = np.cumsum(np.r_[True, by[1:] != by[:-1]]) - 1
    at = np.arange(by.size) + window * run
    laid = np.full(by.size + window * (int(run[-1]) + 1), np.nan)
    laid[at] = values
    return bottleneck.move_median(laid, window, min_count=1)[at + (window - 1) // 2]
