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

Notebooks run through the builders' own harness (``notebooks/_nbbuild.py``,
``execute``): each gets a kernel of its own, shut down and checked gone before
the next starts (a finished notebook's kernel still holds 1 to 1.5 GB of JAX and
Mitsuba state). The tests run one after another, so at most one kernel is alive
at a time; ``test_the_kernel_is_gone_after_a_notebook`` checks the shutdown.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_notebook

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


def _harness():
    """``notebooks/_nbbuild.py``, the builders' harness: the tests execute notebooks exactly as it does."""
    spec = importlib.util.spec_from_file_location("_nbbuild", NOTEBOOK_DIR / "_nbbuild.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


nbbuild = _harness()


def test_notebooks_exist():
    assert NOTEBOOK_DIR.is_dir(), f"{NOTEBOOK_DIR} is missing"
    assert NOTEBOOKS, f"no *.ipynb in {NOTEBOOK_DIR}: the tutorials are part of the test suite"


def test_kernel_is_this_python():
    """The notebooks run in the interpreter that runs the tests (the venv), in notebooks/."""
    nb = new_notebook(cells=[new_code_cell("import os, sys\nprint(sys.prefix)\nprint(os.getcwd())")])
    out = nbbuild.execute(nb).cells[0].outputs
    lines = "".join(o.get("text", "") for o in out if o.get("output_type") == "stream").splitlines()
    assert lines[0] == sys.prefix, f"kernel runs {lines[0]!r}, not this interpreter's prefix {sys.prefix!r}"
    assert Path(lines[1]).resolve() == NOTEBOOK_DIR


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path: Path):
    nb = nbformat.read(path, as_version=4)
    assert any(c.cell_type == "code" for c in nb.cells), f"{path.name} has no code cells"
    nbbuild.execute(nb)


def test_the_kernel_is_gone_after_a_notebook():
    """``kernel()`` shuts its kernel down: after the block the process has exited."""
    with nbbuild.kernel() as km:
        process = km.provisioner.process
        assert process.poll() is None  # running inside the block
    assert process.poll() is not None
