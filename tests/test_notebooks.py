"""The tutorials in ``notebooks/`` run from top to bottom without an error.

Every ``notebooks/*.ipynb`` is executed with nbclient in a fresh kernel (working
directory ``notebooks/``, as a reader opening it in Jupyter gets), and any cell
error fails the test. A missing notebook directory or an empty one fails too, so
a deleted tutorial cannot pass silently.

The kernel is this interpreter's: the kernelspec is looked up only in
``sys.prefix`` (where ``make`` installs the venv's ``python3`` kernel; ipykernel's
built-in spec, which also runs ``sys.executable``, is the fallback), never in the
user's or the system's Jupyter directories, where a ``python3`` kernel may point
at another Python without diffshade. ``test_kernel_is_this_python`` checks it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import AsyncKernelManager
from nbclient import NotebookClient
from nbformat.v4 import new_code_cell, new_notebook

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL_NAME = "python3"
#: Per cell; the tutorials are sized to run in well under a minute in total.
CELL_TIMEOUT_S = 300


def _kernel_manager() -> AsyncKernelManager:
    """A kernel manager that can only start this interpreter's ``python3`` kernel."""
    kernel_dirs = [str(Path(sys.prefix) / "share" / "jupyter" / "kernels")]
    specs = KernelSpecManager(kernel_dirs=kernel_dirs, ensure_native_kernel=True)
    return AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=specs)


def _execute(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    client = NotebookClient(
        nb,
        km=_kernel_manager(),
        timeout=CELL_TIMEOUT_S,
        kernel_name=KERNEL_NAME,
        allow_errors=False,  # a cell error raises CellExecutionError, naming the cell
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    return client.execute()


def test_notebooks_exist():
    assert NOTEBOOK_DIR.is_dir(), f"{NOTEBOOK_DIR} is missing"
    assert NOTEBOOKS, f"no *.ipynb in {NOTEBOOK_DIR}: the tutorials are part of the test suite"


def test_kernel_is_this_python():
    """The notebooks run in the interpreter that runs the tests (the venv), in notebooks/."""
    nb = new_notebook(cells=[new_code_cell("import os, sys\nprint(sys.prefix)\nprint(os.getcwd())")])
    out = _execute(nb).cells[0].outputs
    lines = "".join(o.get("text", "") for o in out if o.get("output_type") == "stream").splitlines()
    assert lines[0] == sys.prefix, f"kernel runs {lines[0]!r}, not this interpreter's prefix {sys.prefix!r}"
    assert Path(lines[1]).resolve() == NOTEBOOK_DIR


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path: Path):
    nb = nbformat.read(path, as_version=4)
    assert any(c.cell_type == "code" for c in nb.cells), f"{path.name} has no code cells"
    _execute(nb)
