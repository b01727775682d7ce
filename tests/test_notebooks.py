"""Every research notebook (``notebooks/*.ipynb``) runs top to bottom in a fresh kernel.

They run with ``FLOWTRACK_NOTEBOOK_SCALE=small`` (shorter cases, fewer seeds) so that CI
stays fast; any cell error fails the test. The kernel is this interpreter's own: the
``python3`` kernel that ipykernel provides for ``sys.executable``, never a ``python3``
kernelspec that may be installed elsewhere for another Python. The committed notebooks
must also carry the outputs of a complete run (no error outputs, every code cell run in
order), since readers see those.
"""

import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="notebook tests need nbformat ([dev] extra)")
nbclient = pytest.importorskip("nbclient", reason="notebook tests need nbclient ([dev] extra)")
pytest.importorskip("ipykernel", reason="notebook tests need ipykernel ([dev] extra)")
pytest.importorskip("matplotlib", reason="the notebooks draw with matplotlib ([dev] extra)")

from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402 (after the skips)
from jupyter_client.manager import KernelManager  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 600


def run_notebook(path: Path, **env) -> nbformat.NotebookNode:
    """Execute the notebook at ``path`` in a fresh kernel of this Python, in its folder.

    ``env`` is added to the kernel's environment on top of the small scale; raises
    :class:`nbclient.exceptions.CellExecutionError` at the first failing cell.
    """
    nb = nbformat.read(path, as_version=4)
    kernel_env = {
        **os.environ,
        "FLOWTRACK_NOTEBOOK_SCALE": "small",
        # The kernel imports this checkout's flowtrack even when it is not installed.
        "PYTHONPATH": os.pathsep.join(
            filter(None, [str(ROOT / "src"), os.environ.get("PYTHONPATH")])
        ),
        **env,
    }
    # No kernelspec directories: only ipykernel's own python3 spec, whose command is
    # sys.executable, so the notebooks run in the interpreter (and venv) running the tests.
    km = KernelManager(kernel_name="python3", kernel_spec_manager=KernelSpecManager(kernel_dirs=[]))
    client = nbclient.NotebookClient(
        nb,
        km=km,
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(path.parent)}},
    )
    client.execute(env=kernel_env)
    return nb


def outputs(nb, output_type: str) -> list:
    return [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.output_type == output_type
    ]


def test_the_notebooks_are_there():
    names = [p.name for p in NOTEBOOKS]
    assert names[:5] == [
        "01_quick_start.ipynb",
        "02_fig5b_kalman.ipynb",
        "03_flow_vs_km_congestion.ipynb",
        "04_solvers.ipynb",
        "05_ngsim_i80.ipynb",
    ]


def test_the_kernel_is_this_python(tmp_path):
    probe = nbformat.v4.new_notebook(
        cells=[nbformat.v4.new_code_cell("import sys; print(sys.executable)")]
    )
    path = tmp_path / "probe.ipynb"
    nbformat.write(probe, path)
    printed = outputs(run_notebook(path), "stream")[0]["text"].strip()
    assert Path(printed).resolve() == Path(sys.executable).resolve()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_notebook_is_a_clean_complete_run(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert not outputs(nb, "error"), f"{path.name} is committed with an error output"
    counts = [c.execution_count for c in nb.cells if c.cell_type == "code"]
    assert counts == list(range(1, len(counts) + 1)), f"{path.name}: not one run, in order"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(path):
    nb = run_notebook(path)
    assert not outputs(nb, "error")


def test_ngsim_notebook_stops_cleanly_without_the_data(tmp_path):
    nb = run_notebook(NOTEBOOK_DIR / "05_ngsim_i80.ipynb", FLOWTRACK_SHARED_DIR=str(tmp_path))
    printed = "".join(o["text"] for o in outputs(nb, "stream"))
    assert "not found" in printed
    # Nothing after the check produced anything: no tables, no figures.
    assert not outputs(nb, "display_data") and not outputs(nb, "execute_result")
