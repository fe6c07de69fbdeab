"""Helpers shared by the fits/ scripts: argument types and atomic JSON output.

Neighbours: every fits/<name>.py (each puts this folder on ``sys.path`` so that
``import _common`` works however the script is run or loaded).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def json_ready(x):
    """``x`` with arrays as lists of floats (non-finite as None), for ``json.dump``."""
    if isinstance(x, dict):
        return {k: json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    a = np.asarray(x)
    if a.dtype.kind in "fiu":
        a = a.astype(np.float64)
        if a.ndim == 0:
            return float(a) if np.isfinite(a) else None
        return [float(v) if np.isfinite(v) else None for v in a.reshape(-1)]
    return x


def write_json(path: str, data: dict) -> None:
    """``data`` as JSON at ``path``, written atomically."""
    from diffshade.io.images import atomic_output

    with atomic_output(path) as tmp, open(tmp, "w") as f:
        json.dump(json_ready(data), f, indent=2)
