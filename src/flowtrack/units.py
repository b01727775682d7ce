"""Quantities with units as people type them: durations (``60s``, ``10min``, ``1h``) and
distances (``15m``, ``1.6km``). Plain numbers are seconds or metres."""

from __future__ import annotations

import re

_NUMBER = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
_DURATION = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "min": 60.0, "h": 3600.0}
_DISTANCE = {"": 1.0, "m": 1.0, "km": 1000.0, "cm": 0.01}


def _parse(text, units: dict[str, float], what: str) -> float:
    if isinstance(text, int | float):
        return float(text)
    match = re.fullmatch(_NUMBER + r"\s*([a-zA-Z]*)", str(text).strip())
    if not match or match.group(2).lower() not in units:
        names = ", ".join(u for u in units if u)
        raise ValueError(f"cannot read {text!r} as a {what} (a number, optionally with {names})")
    return float(match.group(1)) * units[match.group(2).lower()]


def duration_s(text) -> float:
    """Seconds from ``'60s'``, ``'10min'``, ``'1h'``, ``'250ms'`` or a plain number of seconds."""
    return _parse(text, _DURATION, "duration")


def distance_m(text) -> float:
    """Metres from ``'15m'``, ``'1.6km'`` or a plain number of metres."""
    return _parse(text, _DISTANCE, "distance")
