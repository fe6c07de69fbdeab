"""Test configuration: float64 everywhere (gradients are compared with finite differences)."""

import jax

jax.config.update("jax_enable_x64", True)
