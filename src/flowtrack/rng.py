"""Named random streams: one generator per component, derived from one seed.

Each component (arrivals of a lane, drivers, each sensor fault, ...) draws from its own
stream, so switching one fault on or off, or changing how much one component draws, does not
reshuffle the others.
"""

from __future__ import annotations

import zlib

import numpy as np


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator named ``name`` under ``seed`` (stable across runs and platforms)."""
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(key,)))
