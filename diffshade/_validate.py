"""Input validators shared by every package: each raises a ``ValueError`` that names the problem.

One home for the checks that several packages need (counts, meshes, JSON-ready
values), so that the same input gets the same message wherever it enters.
Value checks that belong to one object (a light's fields, a material's
coefficients) stay with that object.
"""

from __future__ import annotations

import argparse
import math
import os

import jax.numpy as jnp
import numpy as np

__all__ = [
    "positive_int",
    "positive_number",
    "shading_dtype",
    "positive_int_arg",
    "nonnegative_int_arg",
    "number_arg",
    "check_mesh_shapes",
    "face_index_array",
    "check_face_range",
    "validate_mesh",
    "validate_image",
    "json_ready",
    "check_memory",
    "available_memory",
    "flag",
]


def positive_int(x, name: str, *, where: str | None = None, minimum: int = 1) -> int:
    """``x`` as an ``int`` if it is an integer ``>= minimum`` (bools are not), else a ``ValueError``."""
    prefix = f"{where}: " if where else ""
    if isinstance(x, bool) or not isinstance(x, (int, np.integer, float, np.floating)) or int(x) != x:
        raise ValueError(f"{prefix}{name} must be an integer >= {minimum}, got {x!r}")
    if int(x) < minimum:
        raise ValueError(f"{prefix}{name} must be an integer >= {minimum}, got {x!r}")
    return int(x)


def flag(x, name: str, *, where: str | None = None) -> bool:
    """``x`` if it is a bool (numpy's too), else a ``TypeError``: ``gather="no"`` is not silently true."""
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    prefix = f"{where}: " if where else ""
    raise TypeError(f"{prefix}{name} must be True or False, got {x!r}")


def shading_dtype(dtype, where: str):
    """``dtype`` as a ``jnp.dtype`` if it is float32 or float64 (None: JAX's default float), else a ``ValueError``.

    The shading stage is real arithmetic: an integer dtype would round every
    radiance to 0, a complex or half one is not what its tolerances assume.
    """
    if dtype is None:
        return jnp.dtype(jnp.result_type(float))
    try:
        d = jnp.dtype(dtype)
    except TypeError:
        raise ValueError(f"{where}: dtype must be float32 or float64, got {dtype!r}") from None
    if d not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"{where}: dtype must be float32 or float64, got {d}")
    return d


def positive_number(x, name: str, *, where: str | None = None) -> float:
    """``x`` as a ``float`` if it is a finite real number > 0 (bools are not), else a ``ValueError``."""
    prefix = f"{where}: " if where else ""
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not math.isfinite(x) or x <= 0:
        raise ValueError(f"{prefix}{name} must be a finite number > 0, got {x!r}")
    return float(x)


def positive_int_arg(text: str, minimum: int = 1, what: str = "a positive integer") -> int:
    """argparse ``type=``: an integer >= ``minimum`` (1) from the command line."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
    return value


def nonnegative_int_arg(text: str) -> int:
    """argparse ``type=``: an integer >= 0 from the command line."""
    return positive_int_arg(text, 0, "an integer >= 0")


def number_arg(text: str) -> float:
    """argparse ``type=``: a finite real number from the command line."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def available_memory() -> int | None:
    """Bytes of memory the system can still give (Linux ``MemAvailable``; else the physical size; None if unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(nbytes: float, what: str, lower: str) -> None:
    """A ValueError, before allocating, when ``what`` would need more memory than the system has free.

    ``nbytes`` is an estimate (a refusal says so, with both sizes); ``lower`` names
    the knob that shrinks it. Failing here takes a moment; failing in the
    allocation would come after the work before it, as a traceback.
    """
    free = available_memory()
    if free is not None and nbytes > free:
        raise ValueError(
            f"{what} needs about {_gib(nbytes)} of memory, more than the {_gib(free)} this machine has free: lower {lower}"
        )


def _gib(n: float) -> str:
    """``n`` bytes in MiB, GiB, TiB or PiB, three significant digits."""
    for unit, size in (("PiB", 2**50), ("TiB", 2**40), ("GiB", 2**30)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 2**20:.3g} MiB"


def check_mesh_shapes(vertices, faces, where: str) -> None:
    """A ValueError unless ``vertices`` is ``(V, 3)`` and ``faces`` is ``(F, 3)``.

    Reads only the arrays' static shapes, so it holds for JAX tracers too (the
    differentiable vertex normals take traced vertices and faces).
    """
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise ValueError(f"{where}: faces must have shape (F, 3), got {tuple(faces.shape)}")
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"{where}: vertices must have shape (V, 3), got {tuple(vertices.shape)}")


def face_index_array(faces, where: str) -> np.ndarray:
    """``faces`` as a numpy integer array, or a ValueError naming a non-integer dtype (shape unchecked)."""
    f = np.asarray(faces)
    if f.size == 0:  # `[]` is float64 to numpy; an empty list of faces is still a list of faces
        f = np.zeros((0, 3), np.int64)
    if not np.issubdtype(f.dtype, np.integer):  # bools are not integers to numpy
        raise ValueError(f"{where}: faces must be an integer array of vertex indices, got dtype {f.dtype}")
    return f


def check_face_range(faces: np.ndarray, num_vertices: int, where: str) -> None:
    """A ValueError naming the first vertex index of ``faces`` outside ``[0, num_vertices)``."""
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        bad = int(faces.min()) if faces.min() < 0 else int(faces.max())
        raise ValueError(f"{where}: face index {bad} out of range for {num_vertices} vertices")


def validate_mesh(vertices, faces, where: str):
    """``(vertices (V, 3) float64, faces (F, 3) int64)``, or a ValueError naming ``where`` and the problem."""
    f = face_index_array(faces, where)
    v = np.asarray(vertices)
    if v.size == 0 and f.ndim == 2 and f.shape[0] == 0:
        v = v.reshape(0, 3)
    check_mesh_shapes(v, f, where)
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise ValueError(f"{where}: vertices must be a real numeric array, got dtype {v.dtype}")
    v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(v), axis=1))[0])
        raise ValueError(f"{where}: vertices must be finite; vertex {bad} is {v[bad].tolist()}")
    check_face_range(f, v.shape[0], where)
    return v, f.astype(np.int64)


def validate_image(image, where: str, dtype=np.float64) -> np.ndarray:
    """``image`` as a ``dtype`` numpy ``(H, W, 3)`` array of finite real numbers, or a ValueError naming ``where``.

    The finiteness check runs after the cast, so a value too large for ``dtype``
    is reported as the infinity it would become.
    """
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{where} must be an (H, W, 3) image with H, W > 0, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{where} must hold real numbers, got dtype {a.dtype}")
    with np.errstate(over="ignore"):  # an overflow is reported below, as the inf it makes
        a = a.astype(dtype)
    bad = ~np.isfinite(a)
    if bad.any():
        n_nan = int(np.isnan(a).sum())
        rows, cols = np.nonzero(bad.any(axis=-1))
        raise ValueError(
            f"{where} holds {int(bad.sum())} non-finite values ({n_nan} NaN, {int(bad.sum()) - n_nan} inf) in "
            f"{rows.size} pixels, the first at (row {rows[0]}, column {cols[0]})"
        )
    return a


def json_ready(x):
    """``x`` for strict JSON: numpy and JAX values as Python ones, non-finite floats as None, sets sorted."""
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, (set, frozenset)):
        return sorted(json_ready(v) for v in x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if hasattr(x, "__array__") and not isinstance(x, str):
        return json_ready(np.asarray(x).tolist())
    return x
