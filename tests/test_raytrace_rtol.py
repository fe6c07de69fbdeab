"""``render(method="raytrace", rtol=)``: the ray tree's depth chosen with the film's knobs, against the deep tree.

The reference for the depth is the same tree traced to depth 16 with no cutoff
(``raytrace.prepare``, not the pilots' code); the depth's estimate must cover
the true error of the depth it chose, and that depth must be within 2x of the
cheapest one that meets the depth's share by exhaustive search.
"""

import math
import warnings

import numpy as np
import pytest

import diffshade as ds
from diffshade import raytrace
from diffshade.render._accuracy import RAYTRACE_DEPTHS, relative_rmse


@pytest.fixture(scope="module")
def whitted():
    scene = ds.scenes.builtin("whitted", width=32, height=24)
    reference = np.asarray(raytrace.prepare(scene, depth=16, cutoff=0.0)(scene.params))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="raytrace: the depth")
        errors = {d: relative_rmse(np.asarray(raytrace.prepare(scene, depth=d)(scene.params)), reference)
                  for d in RAYTRACE_DEPTHS[:-1]}
    return scene, errors


@pytest.mark.parametrize("rtol", [0.05, 0.01])
def test_rtol_chooses_a_depth_whose_error_it_covers(whitted, rtol):
    scene, errors = whitted
    _, info = ds.render(scene, method="raytrace", rtol=rtol, return_info=True)
    share = rtol / math.sqrt(3.0)
    assert info.depth in errors
    assert errors[info.depth] <= info.error_depth * 1.05, (info.depth, errors, info.error_depth)  # honest
    assert info.error_depth <= share
    cheapest = min(d for d, e in errors.items() if e <= share)
    assert info.depth <= 2 * cheapest, (info.depth, cheapest, errors)
    assert info.error_estimate >= info.error_depth
    depth_steps = [s for s in info.steps if len(s) == 4]
    assert [s[2] for s in depth_steps] == list(RAYTRACE_DEPTHS[: len(depth_steps)])


def test_rtol_and_depth_together_are_an_error(whitted):
    scene, _ = whitted
    with pytest.raises(TypeError, match="rtol= or depth="):
        ds.render(scene, method="raytrace", rtol=0.01, depth=4)
