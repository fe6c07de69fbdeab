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
