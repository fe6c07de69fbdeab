"""Test configuration: float64 everywhere, skips fail, caches released per file, each file's time and memory reported.

- float64: gradients are compared with finite differences.
- A skip fails the session (below).
- After each test file, JAX's compiled programs and Dr.Jit's kernel cache are
  released: a file's renderers are compiled for its own scenes and are not
  reused by the next file (scenes differ in size and effects), and over a whole
  suite the compiled programs are what holds the memory (several GB kept alive
  otherwise). A file that wants to share a renderer between its tests does so
  with a module-scoped fixture.
- JAX's persistent compilation cache (on by default in diffshade, under the
  user's cache folder) goes to a fresh folder of this session, removed at its
  end: the suite neither reads programs compiled by an earlier run (its times
  are a clean clone's) nor writes into the user's cache, while the processes it
  starts (notebook kernels, command-line runs) and the files after a release
  read what the session compiled already. ``DIFFSHADE_JAX_CACHE`` set by the
  caller is kept.
- The terminal summary lists each file's time (its tests' setup, call and
  teardown) and the resident memory of the process that ran it after it (under
  pytest-xdist, each worker's figures are collected by the controller) (``--file-times`` to show it in a plain run; shown
  whenever ``--durations`` is given), so a slow or heavy file stands out.
"""

import gc
import os
import resource
import shutil
import sys
import tempfile
from collections import defaultdict

import jax
import pytest

from diffshade._xla import CACHE_ENV

jax.config.update("jax_enable_x64", True)

_session_cache = None
if CACHE_ENV not in os.environ:
    _session_cache = tempfile.mkdtemp(prefix="diffshade-tests-jax-")
    os.environ[CACHE_ENV] = _session_cache


def pytest_unconfigure(config):
    if _session_cache is not None:
        shutil.rmtree(_session_cache, ignore_errors=True)


@pytest.fixture(scope="module")
def _variant_before_the_module():
    """Mitsuba, and after the module the variant that was set before it (``mitsuba_scalar``)."""
    import mitsuba as mi

    previous = mi.variant()
    yield mi
    if previous is not None and mi.variant() != previous:
        mi.set_variant(previous)


@pytest.fixture
def mitsuba_scalar(_variant_before_the_module):
    """Mitsuba in ``scalar_rgb`` for the test; the variant set before the module is restored after it.

    Restored per module, not per test: a switch of variant costs 0.08 s (Mitsuba
    imports its Python integrators again), and switching back and forth around
    every test was 20 s of the suite (test_load alone 124 switches).
    """
    mi = _variant_before_the_module
    if mi.variant() != "scalar_rgb":
        mi.set_variant("scalar_rgb")
    return mi


# A skipped test is a hole in the cross-validation, not a pass (Mitsuba and the
# notebooks must run for real): any skip fails the session.
_skipped = []


def pytest_runtest_logreport(report):
    # runs where the report is made and, under pytest-xdist, again in the controller
    if report.skipped:
        _skipped.append(report.nodeid)
    _file_seconds[report.nodeid.split("::")[0]] += report.duration


def pytest_sessionfinish(session, exitstatus):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # a pytest-xdist worker: its memory figures go to the controller
        workeroutput["diffshade_file_rss"] = dict(_file_rss)
        workeroutput["diffshade_peak_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if _skipped and exitstatus == 0:
        session.exitstatus = 1


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist's controller: collect a finished worker's memory figures."""
    out = getattr(node, "workeroutput", None) or {}
    _file_rss.update(out.get("diffshade_file_rss", {}))
    _worker_peaks_kb.append(out.get("diffshade_peak_kb", 0))


def pytest_terminal_summary(terminalreporter, config):
    if _file_seconds and (config.getoption("--file-times") or config.getoption("durations", None)):
        _report_files(terminalreporter)
    if _skipped:
        terminalreporter.write_line(f"FAILED: {len(_skipped)} test(s) skipped; skips are not allowed here:", red=True)
        for nodeid in _skipped[:20]:
            terminalreporter.write_line(f"  {nodeid}", red=True)


# --------------------------------------------------------------------------- the longest files first

#: Every test file, longest first (measured at 2c57920: the seven slowest files each on its own, the rest in one process);
#: a file not listed runs after them, in collection order (test_architecture.py fails on one). The two
#: workers of ``make test`` (``--dist loadfile --no-loadscope-reorder``) take files in this
#: order as they fall free, so that no long file starts last and keeps one worker busy
#: while the other idles (xdist's own order is by the number of tests in a file).
LONGEST_FIRST = (
    "tests/test_radiosity_render.py",
    "tests/test_radiosity_solve.py",
    "tests/test_fit.py",
    "tests/test_area_light.py",
    "tests/test_mitsuba.py",
    "tests/test_accuracy_on_request.py",
    "tests/test_render.py",
    "tests/test_raytrace_bundles.py",
    "tests/test_raytrace.py",
    "tests/test_raytrace_mitsuba.py",
    "tests/test_raytrace_rtol.py",
    "tests/test_radiosity_hierarchy.py",
    "tests/test_geometry.py",
    "tests/test_textures.py",
    "tests/test_fits.py",
    "tests/test_film.py",
    "tests/test_form_factors.py",
    "tests/test_shadows.py",
    "tests/test_cli.py",
    "tests/test_cli_fit.py",
    "tests/test_mitsuba_plugins.py",
    "tests/test_raytrace_fit.py",
    "tests/test_docs.py",
    "tests/test_load.py",
    "tests/test_bad_input.py",
    "tests/test_color.py",
    "tests/test_illumination.py",
    "tests/test_backends.py",
    "tests/test_radiosity_patches.py",
    "tests/test_report.py",
    "tests/test_raster.py",
    "tests/test_numerics.py",
    "tests/test_notebooks.py",
    "tests/test_drjit_backend.py",
    "tests/test_load_optics.py",
    "tests/test_export.py",
    "tests/test_metrics.py",
    "tests/test_optics.py",
    "tests/test_sphere_rays.py",
    "tests/test_architecture.py",
    "tests/test_camera.py",
    "tests/test_validate.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {path: k for k, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable: the rest keep their order


# --------------------------------------------------------------------------- per-file release and accounting

_file_seconds: dict = defaultdict(float)
_file_rss: dict = {}
_worker_peaks_kb: list = []


def pytest_addoption(parser):
    parser.addoption("--file-times", action="store_true", help="list each test file's time and the memory after it")


def _rss_bytes() -> int:
    """This process's resident memory now (Linux /proc; 0 where it is not available)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize()
    except OSError:
        return 0


def _release_caches():
    """Free the compiled programs of the file that just finished (JAX, and Dr.Jit where it is loaded)."""
    jax.clear_caches()
    drjit = sys.modules.get("drjit")
    if drjit is not None:
        drjit.flush_kernel_cache()
        drjit.flush_malloc_cache()
    gc.collect()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    yield
    path = item.nodeid.split("::")[0]
    if nextitem is None or nextitem.nodeid.split("::")[0] != path:
        _release_caches()
        _file_rss[path] = _rss_bytes()


def _report_files(terminalreporter):
    peak = max([resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, *_worker_peaks_kb]) / 2**20  # kB on Linux
    total = sum(_file_seconds.values())
    where = f"of the largest of {len(_worker_peaks_kb)} worker processes" if _worker_peaks_kb else "of this process"
    terminalreporter.write_sep("=", f"time per test file ({total:.0f} s of tests in all; peak memory {where} {peak:.2f} GB)")
    for path, seconds in sorted(_file_seconds.items(), key=lambda kv: -kv[1]):
        rss = _file_rss.get(path, 0) / 2**30
        terminalreporter.write_line(f"{seconds:8.1f} s {100 * seconds / max(total, 1e-9):5.1f} %   {rss:5.2f} GB after   {path}")
