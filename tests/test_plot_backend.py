"""flowtrack.plot draws headless by default but keeps a backend someone else chose (Jupyter)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

SRC = Path(__file__).resolve().parents[1] / "src"

DRAW = """
import matplotlib
{setup}
import pandas as pd
from flowtrack import plot
tr = pd.DataFrame({{"vehicle_id": ["a", "a"], "t": [0.0, 1.0], "x_m": [0.0, 20.0],
                   "lane": [0, 0], "speed_mps": [20.0, 20.0]}})
plot.time_space(tr)
print(matplotlib.get_backend().lower())
"""


def backend_after_drawing(setup: str = "", mplbackend: str | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), env.get("PYTHONPATH", "")])
    if mplbackend:
        env["MPLBACKEND"] = mplbackend
    out = subprocess.run(
        [sys.executable, "-c", DRAW.format(setup=setup)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.split()[-1]


def test_headless_by_default():
    assert backend_after_drawing() == "agg"


def test_keeps_the_backend_of_mplbackend():
    # What a Jupyter kernel does (with its inline backend); svg needs no display.
    assert backend_after_drawing(mplbackend="svg") == "svg"


def test_keeps_the_backend_pyplot_was_set_up_with():
    setup = "matplotlib.use('svg')\nimport matplotlib.pyplot"
    assert backend_after_drawing(setup) == "svg"
