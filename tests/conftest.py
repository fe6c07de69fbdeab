"""Test configuration: float64 everywhere (gradients are compared with finite differences)."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def mitsuba_scalar():
    """Mitsuba in ``scalar_rgb`` for the test, restoring whatever variant was set before."""
    import mitsuba as mi

    previous = mi.variant()
    mi.set_variant("scalar_rgb")
    yield mi
    if previous is not None and previous != "scalar_rgb":
        mi.set_variant(previous)


# A skipped test is a hole in the cross-validation, not a pass (Mitsuba and the
# notebooks must run for real): any skip fails the session.
_skipped = []


def pytest_runtest_logreport(report):
    if report.skipped:
        _skipped.append(report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    if _skipped and exitstatus == 0:
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter):
    if _skipped:
        terminalreporter.write_line(f"FAILED: {len(_skipped)} test(s) skipped; skips are not allowed here:", red=True)
        for nodeid in _skipped[:20]:
            terminalreporter.write_line(f"  {nodeid}", red=True)
