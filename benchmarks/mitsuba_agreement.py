#!/usr/bin/env python
"""How closely diffshade agrees with Mitsuba 3: the cross-validation cases of tests/test_mitsuba.py, measured.

docs/mitsuba.md's agreement table is generated from what this writes, so the
numbers it shows are the numbers of the cases the test suite checks, at the
suite's settings (64 x 64 films, 128 spp, area lights 2048 spp), not a separate
set of scenes.

**Cases.** Every test of ``tests/test_mitsuba.py`` that compares through that
module's ``_check`` is run as the suite runs it (every ``parametrize`` value).
The module's own assertions stay in force; a case that fails them is recorded
with ``passed: false`` and the message, not dropped. ``_check`` and the
module's ``image_errors`` are wrapped to record, per case, the measures on
interior pixels (``diffshade.io.metrics``: relative RMSE and median relative
difference against the mean of two Mitsuba renders, and Mitsuba's own noise
from their difference), the diffshade settings the test used (supersampling,
model allowance) and the wall time of the case (Mitsuba's renders included).

**Pixel integration.** Mitsuba's box filter makes a pixel the mean over its
area; diffshade samples points. On the sharpest highlight of the matrix
(modified Phong, n = 30, point light) the script measures diffshade at
supersample 1, 2 and 4 against a ``REFERENCE_SPP`` Mitsuba render of the same
dict (``diffshade.mitsuba.compare``'s measures), so that the model allowance
the tests use rests on a figure in the JSON.

Writes ``benchmarks/results/mitsuba_agreement.json``.

    python benchmarks/mitsuba_agreement.py            # every case (a few minutes on 2 cores)
    python benchmarks/mitsuba_agreement.py -k shadow  # cases whose test name contains "shadow"; writes *_quick.json
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import inspect
import itertools
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)  # the suite's setting (tests/conftest.py): the same numbers

import mitsuba as mi  # noqa: E402

import diffshade as ds  # noqa: E402
import diffshade.mitsuba  # noqa: E402,F401  (registers the phong BSDF and attenuated_point emitter)
from diffshade.io.metrics import image_errors, scene_interior_mask  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, load_average, machine_info, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CASES = ROOT / "tests" / "test_mitsuba.py"
#: The sources whose change could change these figures; the cases and their settings are the test module's.
MEASURES = (*RENDER_PIPELINE, "diffshade/mitsuba", "diffshade/io", "tests/test_mitsuba.py")
VARIANT = "llvm_ad_rgb"
#: Mitsuba's samples for the pixel-integration study: its noise (~1e-3 relative) well under the effect (~1e-2).
REFERENCE_SPP = 2048


def log(msg):
    print(msg, flush=True)


def cases_module():
    """tests/test_mitsuba.py, imported by path (the tests folder is not a package; it imports ``helpers``)."""
    sys.path.insert(0, str(CASES.parent))
    spec = importlib.util.spec_from_file_location("_mitsuba_cases", CASES)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def parameter_sets(fn):
    """Every keyword combination of ``fn``'s ``pytest.mark.parametrize`` marks (one empty set without them)."""
    axes = []
    for mark in getattr(fn, "pytestmark", []):
        if mark.name != "parametrize":
            continue
        names = [n.strip() for n in mark.args[0].split(",")] if isinstance(mark.args[0], str) else list(mark.args[0])
        # a pytest.param(...) holds its values as a tuple already (its marks are not values)
        values = [v.values if hasattr(v, "marks") else (v if len(names) > 1 else (v,)) for v in mark.args[1]]
        axes.append([dict(zip(names, v)) for v in values])
    return [functools.reduce(lambda a, b: {**a, **b}, combo, {}) for combo in itertools.product(*axes)]


def comparison_tests(module, keyword=None):
    """``(name, function)`` of the module's tests that compare through ``_check``, in file order."""
    tests = [(name, fn) for name, fn in vars(module).items() if name.startswith("test_") and callable(fn)]
    tests = [(n, f) for n, f in tests if "_check(" in inspect.getsource(f)]
    if keyword:
        tests = [(n, f) for n, f in tests if keyword in n]
    return sorted(tests, key=lambda t: t[1].__code__.co_firstlineno)


def _record(x):
    """A named tuple as a dict of its fields (an allowance, an agreement), anything else as it is."""
    return {"type": type(x).__name__, **x._asdict()} if hasattr(x, "_asdict") else x


def run_cases(module, keyword=None):
    """Each comparison of the module, as the suite runs it: a list of rows."""
    rows, seen = [], []
    original_check, original_errors = module._check, module.image_errors

    def recording_errors(*args, **kwargs):
        seen.append(original_errors(*args, **kwargs))
        return seen[-1]

    def recording_check(scene, ref_a, ref_b, *args, **kwargs):
        seen.clear()
        settings = {k: v for k, v in kwargs.items() if k != "label"}
        settings.update({f"arg{k}": _record(a) for k, a in enumerate(args)})  # the case's allowance
        row = {"label": kwargs.get("label", ""), "settings": settings}
        try:
            out = original_check(scene, ref_a, ref_b, *args, **kwargs)
            row.update(passed=True, message=None)
            if isinstance(out, tuple) and out and hasattr(out[-1], "_asdict"):
                row["agreement"] = _record(out[-1])  # bias and RMS beyond noise, with standard errors
        except AssertionError as e:
            row.update(passed=False, message=str(e).splitlines()[0])
        if seen:
            row.update(seen[-1].as_dict())
        rows.append(row)

    module._check, module.image_errors = recording_check, recording_errors
    try:
        for name, fn in comparison_tests(module, keyword):
            for params in parameter_sets(fn):
                before, t0 = len(rows), time.perf_counter()
                # a test that writes files (an obj it loads) gets a fresh folder, as pytest's tmp_path
                extra = {"tmp_path": Path(tempfile.mkdtemp())} if "tmp_path" in inspect.signature(fn).parameters else {}
                try:
                    fn(**params, **extra)
                except AssertionError as e:  # an assertion of the test itself, outside _check
                    if len(rows) == before:
                        rows.append({"label": f"{name}{params}", "passed": False, "message": str(e).splitlines()[0]})
                    else:
                        rows[-1].update(passed=False, message=str(e).splitlines()[0])
                for row in rows[before:]:
                    row.update(test=name, params=params, seconds=time.perf_counter() - t0)
                    log(f"  {row['label']:40s} rel RMSE {row.get('rel_rmse', float('nan')):.2e}  "
                        f"noise {row.get('noise_rel_rmse', float('nan')):.2e}  "
                        f"{'ok' if row['passed'] else 'FAILED: ' + row['message']}  ({row['seconds']:.1f} s)")
    finally:
        module._check, module.image_errors = original_check, original_errors
    return rows


def pixel_integration(module, supersamples=(1, 2, 4)):
    """diffshade at each supersampling against a ``REFERENCE_SPP`` Mitsuba render: the sharpest lobe of the matrix."""
    d = module._sphere_scene("point", "modified")
    scene = ds.load(d)
    ref_a, ref_b = (module.mitsuba_render(d, spp=REFERENCE_SPP, seed=s) for s in (0, 7))
    mask = scene_interior_mask(scene)
    rows = []
    for s in supersamples:
        image = np.asarray(ds.render(scene, supersample=s), dtype=np.float64)
        e = image_errors(image, ref_a, mask, reference2=ref_b)  # against the mean of the two; their noise
        rows.append({"supersample": s, **e.as_dict()})
        log(f"  supersample {s}: rel RMSE {e.rel_rmse:.2e} (Mitsuba's noise {e.noise_rel_rmse:.1e})")
    return {"case": "point x modified (n = 30)", "mitsuba_spp": REFERENCE_SPP, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-k", dest="keyword", default=None, help="only the tests whose name contains this (a quick run)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    previous = mi.variant()
    mi.set_variant(VARIANT)
    module = cases_module()
    log(f"== the cases of {CASES.relative_to(ROOT)} ==")
    rows = run_cases(module, args.keyword)
    log("== pixel integration: supersampling against a high-spp reference ==")
    integration = pixel_integration(module) if args.keyword is None else None
    if previous is not None:
        mi.set_variant(previous)
    settings = {k: getattr(module, k) for k in ("SIZE", "SPP", "AREA_SPP", "AREA_SAMPLES", "SUPERSAMPLE",
                                               "MEDIAN_BOUND", "RMSE_BOUND", "SIGMAS") if hasattr(module, k)}
    stem = "mitsuba_agreement" if args.keyword is None else "mitsuba_agreement_quick"
    path = write_json(args.out / f"{stem}.json", {
        "machine": machine_info(),
        "mitsuba": mi.__version__,
        "variant": VARIANT,
        "cases_from": CASES.relative_to(ROOT).as_posix(),
        "settings": settings,
        "cases": rows,
        "pixel_integration": integration,
        "loadavg_at_end": load_average(),
        "wall_s": time.perf_counter() - t_start,
    }, script=__file__, measures=MEASURES)
    failed = [r["label"] for r in rows if not r["passed"]]
    log(f"wrote {path}: {len(rows)} cases, {len(failed)} failed {failed if failed else ''}"
        f"({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
