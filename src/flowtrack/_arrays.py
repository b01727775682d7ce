"""Small NumPy helpers shared by the graph builders."""

from __future__ import annotations

import numpy as np


def ragged_arange(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Runs of consecutive integers, ``concatenate([arange(s, s + c) for s, c in zip(starts,
    counts)])`` without the loop."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) - np.repeat(offsets - starts, counts)


def searchsorted_many(sorted_keys: np.ndarray, low: np.ndarray, high: np.ndarray):
    """``searchsorted(sorted_keys, low, "left")`` and ``searchsorted(sorted_keys, high,
    "right")`` for query bounds in any order: the queries are searched in the order of
    ``low`` (the binary searches then walk the keys forwards, several times faster on large
    unordered queries), which suits bounds ``low ≤ high`` that are ordered alike."""
    order = np.argsort(low, kind="stable")
    first = np.empty(low.size, dtype=np.int64)
    last = np.empty(high.size, dtype=np.int64)
    first[order] = np.searchsorted(sorted_keys, low[order], side="left")
    last[order] = np.searchsorted(sorted_keys, high[order], side="right")
    return first, last
