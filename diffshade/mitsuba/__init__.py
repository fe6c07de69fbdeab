"""The Mitsuba 3 bridge: load Mitsuba scenes, export diffshade scenes, render references, compare.

- ``load(source) -> Scene``: a Mitsuba XML file or scene dict as a diffshade
  ``Scene`` (``_load.py``; also ``diffshade.load``).
- ``to_mitsuba(scene) -> dict``: the scene as a Mitsuba scene dict
  (``_export.py``).
- ``reference(scene, spp)``: Mitsuba's render of the scene in diffshade's units,
  one emitter per pass (``_export.py``); ``reference_passes`` gives the passes.
- ``whitted_reference(scene_dict)``: the direct-light Whitted tree on Mitsuba's
  ray casts and BSDFs, the ray tracer's reference (``_whitted.py``).
- ``compare`` / ``comparison_figure`` / ``error_table``: diffshade against the
  reference (``_compare.py``, ``diffshade compare``).
- ``register(variant)``: diffshade's Mitsuba plugins (the ``phong`` BSDF and the
  ``attenuated_point`` emitter, ``_plugins.py``).

Importing this package registers the plugins with Mitsuba for the variants
diffshade uses (``PLUGIN_VARIANTS``: ``scalar_rgb`` for loading, ``llvm_ad_rgb``
for rendering), so that scenes using them load in Mitsuba itself too. The
caller's Mitsuba variant is left as it was; where none was set, the rendering
variant ``llvm_ad_rgb`` is left set (where it registered): the geometry stage's
Mitsuba back-end casts rays in it, and every switch into a JIT variant makes
Mitsuba reload its AD integrators (about 0.08 s), which a fresh ``diffshade
fit`` process would otherwise pay once per ray query.

Neighbours: scene/ (what ``load`` builds and ``to_mitsuba`` reads), io/metrics.py
(``compare``'s measures).
"""

import mitsuba as _mi

from ._plugins import PLUGIN_VARIANTS as PLUGIN_VARIANTS, register as register

_caller_variant = _mi.variant()
for _variant in PLUGIN_VARIANTS:
    try:
        register(_variant)
    except Exception:  # noqa: BLE001
        # A JIT variant needs Dr.Jit's LLVM back-end (libLLVM, DRJIT_LIBLLVM_PATH). Loading
        # (scalar_rgb) must not depend on it: reference() and to_mitsuba() call
        # register(variant) again and then raise Mitsuba's own error.
        if _variant == "scalar_rgb":
            raise
if _caller_variant is None and "llvm_ad_rgb" in PLUGIN_VARIANTS:
    try:
        _mi.set_variant("llvm_ad_rgb")
    except Exception:  # noqa: BLE001  (no LLVM: loading still works in scalar_rgb, as above)
        pass
del _variant, _caller_variant

from ._compare import (  # noqa: E402  (after the plugins are registered)
    Comparison as Comparison,
    compare as compare,
    comparison_figure as comparison_figure,
    error_table as error_table,
)
from ._export import (  # noqa: E402
    reference as reference,
    reference_passes as reference_passes,
    to_mitsuba as to_mitsuba,
)
from ._load import load as load  # noqa: E402
from ._whitted import whitted_reference as whitted_reference  # noqa: E402
