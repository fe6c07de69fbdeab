"""The notebook builders' shared harness: collect cells, build, execute, write.

``make_NN.py`` scripts create a ``Notebook``, add cells with ``md`` / ``code``
and end with ``nb.main()``:

    python notebooks/make_NN.py            # build, execute, save with outputs
    python notebooks/make_NN.py --no-run   # build only (no outputs)

Notebooks are executed with nbclient in this interpreter's own kernel (the
kernelspec under ``sys.prefix``), working directory ``notebooks/``, so the saved
copy shows its figures when browsed. ``execute`` starts one kernel per notebook
and shuts it down afterwards, checking that its process is gone (nbclient leaves
running a kernel that it was handed rather than started, and each one holds 1 to
1.5 GB of JAX and Mitsuba state).

An executed notebook carries, in its metadata under ``"diffshade"``, the
provenance of its run (``benchmarks/report.py``'s record, as every benchmark
result has): the commit, and a hash of each source its outputs depend on
(``MEASURES``: the ``diffshade`` package, with its builder and this harness).
``tests/test_notebooks.py`` checks that record against the checkout: a notebook
whose sources changed since its run is stale, and the test names the files and
the command that runs it again.
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import sys
import time
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import nbformat
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import AsyncKernelManager
from jupyter_core.utils import run_sync
from nbclient import NotebookClient
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
KERNEL_NAME = "python3"
#: Per cell; the tutorials are sized to run in well under a minute in total.
CELL_TIMEOUT_S = 300
#: What a notebook's outputs depend on besides its builder: the notebooks use only
#: diffshade's public API (and JAX, Mitsuba, matplotlib, whose versions are recorded).
MEASURES = ("diffshade",)
#: Hashed with every notebook, as ``benchmarks/common.py`` is with every benchmark.
HARNESS = ("notebooks/_nbbuild.py",)
#: The packages whose versions a run records (for the reader; not part of the check).
VERSIONED = ("jax", "jaxlib", "mitsuba", "drjit", "numpy", "optimistix", "lineax", "equinox", "matplotlib")


def _report():
    """``benchmarks/report.py`` (standard library only): the provenance records and their check."""
    spec = importlib.util.spec_from_file_location("_diffshade_report", ROOT / "benchmarks" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


report = _report()


def provenance(builder: Path) -> dict:
    """The record an executed notebook carries: ``report.provenance`` of its builder, ``MEASURES`` and ``HARNESS``."""
    return report.provenance(ROOT, builder, MEASURES, common=HARNESS)


def stale(nb: nbformat.NotebookNode) -> list[str]:
    """Why ``nb``'s outputs no longer describe the checkout (``[]`` when they do): no record, or changed sources."""
    record = nb.metadata.get("diffshade", {}).get("provenance")
    if not isinstance(record, dict) or not {"measures", "sources"} <= set(record):
        return ["no provenance record: it was never executed by its builder"]
    return report.stale_sources(ROOT, record)


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def kernel_manager() -> AsyncKernelManager:
    """A kernel manager that can only start this interpreter's ``python3`` kernel.

    Only the kernelspec under ``sys.prefix`` is looked up (where ``make`` installs
    the venv's kernel; ipykernel's built-in spec, which also runs
    ``sys.executable``, is the fallback), never the user's or the system's
    Jupyter directories, where a ``python3`` kernel may run another Python.
    """
    specs = KernelSpecManager(kernel_dirs=[str(Path(sys.prefix) / "share" / "jupyter" / "kernels")], ensure_native_kernel=True)
    return AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=specs)


@contextmanager
def kernel():
    """A fresh kernel in ``notebooks/`` for the block, shut down after it; raises if its process survives."""
    km = kernel_manager()
    # History in memory, as nbclient starts its own kernels: no sqlite file shared between kernels.
    run_sync(km.start_kernel)(cwd=str(HERE), extra_arguments=["--HistoryManager.hist_file=:memory:"])
    process = km.provisioner.process
    try:
        yield km
    finally:
        run_sync(km.shutdown_kernel)(now=True)
    if process.poll() is None:
        raise RuntimeError(f"the notebook kernel (pid {process.pid}) is still running after its shutdown")


def execute(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Run every cell of ``nb`` in place in a kernel of its own; a cell error raises CellExecutionError naming it."""
    with kernel() as km:
        client = NotebookClient(
            nb,
            km=km,
            timeout=CELL_TIMEOUT_S,
            kernel_name=KERNEL_NAME,
            allow_errors=False,
            resources={"metadata": {"path": str(HERE)}},
        )
        return client.execute()


class Notebook:
    """Cells of one tutorial notebook, written to ``notebooks/<name>``."""

    def __init__(self, name: str, description: str, builder: str):
        self.out = HERE / name
        self.description = description
        self.builder = Path(builder).resolve()  # the make_NN.py that builds it: hashed into the provenance
        self.cells: list[tuple[str, str]] = []

    def md(self, text: str) -> None:
        self.cells.append(("markdown", text.strip("\n")))

    def code(self, text: str) -> None:
        self.cells.append(("code", text.strip("\n")))

    def build(self) -> nbformat.NotebookNode:
        nb = new_notebook()
        nb.metadata["kernelspec"] = {"name": KERNEL_NAME, "display_name": "Python 3 (ipykernel)", "language": "python"}
        nb.metadata["language_info"] = {"name": "python"}
        nb.cells = [new_markdown_cell(src) if kind == "markdown" else new_code_cell(src) for kind, src in self.cells]
        return nb

    def main(self) -> None:
        parser = argparse.ArgumentParser(description=self.description)
        parser.add_argument("--no-run", action="store_true", help="write the notebook without executing it")
        args = parser.parse_args()
        nb = self.build()
        if not args.no_run:
            t0 = time.perf_counter()
            execute(nb)
            seconds = time.perf_counter() - t0
            nb.metadata["diffshade"] = {"provenance": provenance(self.builder), "seconds": round(seconds, 1),
                                        "versions": _versions()}
            print(f"executed in {seconds:.1f} s")
        nbformat.validate(nb)
        nbformat.write(nb, self.out)
        print(f"wrote {self.out}")
