"""Result files: values as strict JSON (``json_ready``) written atomically (``write_json``).

The command line (``diffshade fit``, ``diffshade demo``), the ``fits/`` scripts
and the benchmarks all write their numbers through here, so that every result
file has the same rules: numpy and JAX values become Python ones, a non-finite
float becomes ``null`` (strict JSON has no NaN or infinity), and the file
appears whole or not at all.

Neighbours: images.py (``atomic_output``, which this uses), diffshade/_validate.py
(``json_ready`` itself, shared with the benchmarks).
"""

from __future__ import annotations

import json

from .._validate import json_ready
from .images import atomic_output

__all__ = ["json_ready", "write_json"]


def write_json(path, data) -> None:
    """``json_ready(data)`` as indented UTF-8 JSON at ``path``, written atomically; an OSError if it cannot be."""
    text = json.dumps(json_ready(data), indent=2, allow_nan=False)
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text + "\n")
