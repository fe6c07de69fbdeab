"""The tutorials in ``notebooks/`` are their builders' output, executed on the code as it is now.

Each ``notebooks/NN_*.ipynb`` is written by ``notebooks/make_NN.py`` (through the
builders' harness, ``notebooks/_nbbuild.py``), which executes it in a fresh
kernel and fails on any cell error. Like a benchmark result, an executed notebook
carries the provenance of its run (``benchmarks/report.py``'s record: the commit
and a hash of each source its outputs depend on: the ``diffshade`` package, its
builder and the harness). The tests check that:

- every builder has its notebook and every notebook its builder, and a missing or
  empty ``notebooks/`` fails, so a deleted tutorial cannot pass silently;
- the committed notebook's cells are exactly what its builder makes now;
- every code cell ran (an execution count, no error output);
- none of the hashed sources changed since that run: an edit to ``diffshade/``
  or to a builder makes the notebook stale, and the test names the changed files
  and the command that executes it again.

So a green suite means that the outputs a reader sees are those of the code they
read, which running the notebooks here would not show (it discards the outputs),
at none of the two to three minutes of compilation and Mitsuba renders that
running them costs in every suite. What running them in the suite checked
besides, that a notebook kernel on a fresh install is this interpreter's and
imports this checkout's diffshade, ``test_kernel_is_this_python`` checks in a
kernel of its own.

The kernel is this interpreter's: the kernelspec is looked up only in
``sys.prefix`` (where ``make`` installs the venv's ``python3`` kernel; ipykernel's
built-in spec, which also runs ``sys.executable``, is the fallback), never in the
user's or the system's Jupyter directories, where a ``python3`` kernel may point
at another Python without diffshade. Each kernel is shut down and checked gone
(``test_the_kernel_is_gone_after_a_notebook``): a finished notebook's kernel
still holds 1 to 1.5 GB of JAX and Mitsuba state.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
import pytest
from helpers import module_from_path
from nbformat.v4 import new_code_cell, new_notebook

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9]*.ipynb"))
BUILDERS = sorted(NOTEBOOK_DIR.glob("make_*.py"))


# The builders' harness, registered under the name the builders import it by, so that
# loading a builder (``module_from_path``, notebooks/ on the path) reuses it.
nbbuild = sys.modules.setdefault("_nbbuild", module_from_path(NOTEBOOK_DIR / "_nbbuild.py", "_nbbuild"))


def _builder_of(path: Path) -> Path:
    return NOTEBOOK_DIR / f"make_{path.name.split('_', 1)[0]}.py"


def test_notebooks_exist():
    assert NOTEBOOK_DIR.is_dir(), f"{NOTEBOOK_DIR} is missing"
    assert NOTEBOOKS, f"no *.ipynb in {NOTEBOOK_DIR}: the tutorials are part of the test suite"
    assert sorted(map(_builder_of, NOTEBOOKS)) == BUILDERS, (
        f"each notebook NN_*.ipynb needs notebooks/make_NN.py and each builder its notebook: "
        f"notebooks {[p.name for p in NOTEBOOKS]}, builders {[p.name for p in BUILDERS]}")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_its_builders_output_executed_on_the_current_sources(path: Path):
    rerun = f"run `python notebooks/{_builder_of(path).name}`"
    nb = nbformat.read(path, as_version=4)
    builder = module_from_path(_builder_of(path), f"_builder_{path.stem}", NOTEBOOK_DIR).NB
    assert builder.out == path
    built = builder.build()
    got = [(c.cell_type, c.source) for c in nb.cells]
    want = [(c.cell_type, c.source) for c in built.cells]
    assert got == want, f"{path.name}: its cells are not what {_builder_of(path).name} builds now: {rerun}"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cells"
    not_run = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and c.execution_count is None]
    assert not not_run, f"{path.name}: cells {not_run} were never executed: {rerun}"
    errors = [o.get("ename") for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, f"{path.name} shows errors {errors}: {rerun}"
    stale = nbbuild.stale(nb)
    assert not stale, f"{path.name} is stale, {'; '.join(stale)}: {rerun}"


def test_a_changed_source_makes_a_notebook_stale(tmp_path):
    """The check can fail: the record of a run names the measured files, and an edit to one is seen."""
    record = nbbuild.provenance(BUILDERS[0])
    assert "notebooks/_nbbuild.py" in record["sources"] and record["script"] == f"notebooks/{BUILDERS[0].name}"
    assert any(f.startswith("diffshade/") for f in record["sources"])
    nb = new_notebook(cells=[new_code_cell("1")])
    nb.metadata["diffshade"] = {"provenance": record}
    assert nbbuild.stale(nb) == []
    edited = dict(record, sources=dict(record["sources"], **{"diffshade/__init__.py": "0" * 16}))
    nb.metadata["diffshade"] = {"provenance": edited}
    assert nbbuild.stale(nb) == ["changed diffshade/__init__.py"]
    assert nbbuild.stale(new_notebook()) == ["no provenance record: it was never executed by its builder"]


def test_kernel_is_this_python():
    """A notebook kernel runs the interpreter that runs the tests (the venv), in notebooks/, with this checkout's diffshade."""
    import diffshade

    source = "import os, sys\nprint(sys.prefix)\nprint(os.getcwd())\nimport diffshade\nprint(diffshade.__file__)"
    out = nbbuild.execute(new_notebook(cells=[new_code_cell(source)])).cells[0].outputs
    lines = "".join(o.get("text", "") for o in out if o.get("output_type") == "stream").splitlines()
    assert lines[0] == sys.prefix, f"kernel runs {lines[0]!r}, not this interpreter's prefix {sys.prefix!r}"
    assert Path(lines[1]).resolve() == NOTEBOOK_DIR
    assert Path(lines[2]).resolve() == Path(diffshade.__file__).resolve()


def test_the_kernel_is_gone_after_a_notebook():
    """``kernel()`` shuts its kernel down: after the block the process has exited."""
    with nbbuild.kernel() as km:
        process = km.provisioner.process
        assert process.poll() is None  # running inside the block
    assert process.poll() is not None
