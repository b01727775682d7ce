"""Where benchmarks put their results, written so that a failed run leaves no half file."""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


@contextmanager
def _staged(path: Path) -> Iterator[str]:
    """A temporary file beside ``path``, renamed onto it when the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def peak_rss_mib() -> float:
    """This process's peak resident memory, MiB.

    Linux's high-water mark of the process image (``VmHWM``) where it exists: ``ru_maxrss``
    survives ``exec``, so a benchmark child started by a large parent (one that has just
    simulated a case) would report the parent's peak."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict:
    """Python, NumPy, platform, CPUs and load average (1, 5, 15 min) of this run, for a
    result's JSON: the machine is shared, so timings are read against its load."""
    import numpy as np

    return {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()),
    }


def command(script: str, argv=None) -> str:
    """The command line that reproduces this run of ``script`` (its arguments: ``argv``, or
    this process's), for a result's JSON."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["PYTHONPATH=src nice python", f"benchmarks/{script}", *args])


def write_json(path, payload: dict) -> Path:
    """Write ``payload`` as indented JSON, atomically."""
    path = Path(path)
    with _staged(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(payload, fh, indent=2)
    return path


def save_figure(fig, path, dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG, atomically."""
    path = Path(path)
    with _staged(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
