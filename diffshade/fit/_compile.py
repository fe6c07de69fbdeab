"""The fit's compiled pieces, cached in this process by the problem's structure.

A piece is ``jax.jit(fn)`` lowered and compiled for its example arguments'
shapes; the key is the piece's kind, the static problem (``_problem.Spec``, the
solver) and those shapes, so that refitting the same problem with another
target or start compiles nothing.

Across processes, the persistent JAX cache
(``diffshade._xla.enable_compilation_cache``) makes the XLA compile a read, but
JAX must first trace and lower the piece to find it there, and for the fit's
pieces that was most of a warm process's compile time (``benchmarks/cold_start.py``).
So each piece is also kept as a serialised ``jax.export`` program next to that
cache (``exported/``), keyed by everything its program depends on
(``_disk_key``: the kind, the static problem's and the arguments' structure,
their shapes and dtypes, the x64 flag and the other settings that change a
trace (``_FLAGS``), the platform, the versions of jax,
jaxlib, equinox, lineax and optimistix, and a hash of diffshade's own source).
A later process deserialises it and compiles that (a read of the persistent
cache) without tracing. Serialising needs the ``flatbuffers`` package; without
it the pieces are traced in every process. Anything that makes the key unsafe
(an object whose ``repr`` hides its value: a function, an array) or any error
on the way (a program ``jax.export`` cannot carry, such as one with a host
callback; a damaged file) falls back to tracing, as without the cache; a piece
that cannot be exported leaves an empty ``.none`` file under its key, so that
later processes do not try again. The pieces return plain arrays and tuples
for that (``_loop``: the solver's result as a code).

Every piece is compiled with ``COMPILER_OPTIONS``: XLA's classic CPU
emitters instead of its MLIR fusion emitters. On the demo fit they compile the
solver's step in half the time and run it as fast
(``benchmarks/cold_start.py``'s ``emitters`` rows); a JAX that does not know
the option compiles with its defaults.

Neighbours: _start.py (the scan), _loop.py (the step), _fit.py (the Jacobian).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import enable_compilation_cache

__all__ = ["compiled"]

_CACHE: dict = {}
_CACHE_LIMIT = 32

#: XLA options for the fit's pieces (module docstring): the CPU's classic emitters compile faster.
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

_state: dict = {"source": None}


def _shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(jnp.result_type(x))) for x in leaves)


def compiled(kind: str, fn, static, *example):
    """``jax.jit(fn)`` compiled for ``example``'s shapes, cached: ``(compiled, seconds compiling)``."""
    key = (kind, static, _shape_key(example))
    try:
        hit = _CACHE.get(key)
    except TypeError:  # an unhashable user solver: compile every time
        key, hit = None, None
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    out = _exported(kind, fn, static, example) if key is not None else None
    if out is None:
        out = _compile(jax.jit(fn).lower(*example))
    seconds = time.perf_counter() - t0
    if key is not None:
        if len(_CACHE) >= _CACHE_LIMIT:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = out
    return out, seconds


def _compile(lowered):
    """``lowered.compile()`` with ``COMPILER_OPTIONS`` where this XLA knows them (else, once known, without)."""
    options = COMPILER_OPTIONS if _state.get("options_known", True) else None
    if not options or jax.devices()[0].platform != "cpu":
        return lowered.compile()
    try:
        return lowered.compile(options)
    except Exception as err:  # noqa: BLE001 (jax raises its runtime error class: match its message)
        if "No such compile option" not in str(err):
            raise
        _state["options_known"] = False
        return lowered.compile()


# --------------------------------------------------------------------------- the exported programs on disk

#: The libraries whose versions change what a piece traces to (part of every key).
_LIBRARIES = ("jax", "jaxlib", "equinox", "lineax", "optimistix")

#: JAX settings that change what a function traces or lowers to (part of every key).
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion")

#: Angle-bracket reprs (functions) that name one fixed function of optimistix: safe in a key.
_SAFE_REPRS = frozenset({"<function max_norm>", "<function rms_norm>", "<function two_norm>", "<function _default_no_verbose>"})


def _source_hash() -> str:
    """A hash of every Python file of diffshade (what the pieces trace through), once per process."""
    if _state["source"] is None:
        root = Path(__file__).resolve().parent.parent
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
        _state["source"] = h.hexdigest()
    return _state["source"]


@functools.cache
def _versions() -> str:
    out = []
    for name in _LIBRARIES:
        try:
            out.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{name}=?")
    return ",".join(out)


def _sorted_sets(text: str) -> str:
    """``frozenset({...})`` reprs with their items sorted: their order follows string hashing, which differs per process."""
    return re.sub(r"frozenset\(\{([^{}]*)\}\)", lambda m: "frozenset({" + ", ".join(sorted(m.group(1).split(", "))) + "})", text)


def _disk_key(kind: str, static, treedef, leaves) -> str | None:
    """The file name of a piece's exported program, or None where the problem's ``repr`` is no safe key."""
    described = _sorted_sets(repr((kind, static, str(treedef))))
    if any(r not in _SAFE_REPRS for r in re.findall(r"<[^<>]*>", described)):
        return None  # a function (or other object) known only by name: two different ones would collide
    if re.search(r"\b[fiuc]\d+\[|\bbool\[", described):
        return None  # an array in the static problem, shown by shape only: its values would not be in the key
    avals = [(tuple(np.shape(x)), str(jnp.result_type(x)), isinstance(x, (int, float, complex))) for x in leaves]
    device = jax.devices()[0]
    flags = tuple(getattr(jax.config, f, None) for f in _FLAGS)
    text = repr((described, avals, flags, device.platform, device.device_kind, _versions(), _source_hash()))
    return hashlib.sha256(text.encode()).hexdigest()


def _serialisable() -> bool:
    """Whether ``jax.export`` can serialise here: it needs the optional ``flatbuffers`` package."""
    if _state.get("flatbuffers") is None:
        _state["flatbuffers"] = importlib.util.find_spec("flatbuffers") is not None
    return _state["flatbuffers"]


def _exported(kind: str, fn, static, example):
    """``fn`` compiled from its exported program on disk (written first if missing), or None to trace as usual."""
    folder = enable_compilation_cache()
    if folder is None or not _serialisable():
        return None
    leaves, treedef = jax.tree_util.tree_flatten(example)
    try:
        key = _disk_key(kind, static, treedef, leaves)
    except Exception:  # noqa: BLE001 (a repr that fails: no key, trace as usual)
        return None
    if key is None:
        return None
    path = Path(folder) / "exported" / f"{kind}-{key}.bin"
    refused = path.with_suffix(".none")
    if refused.exists():
        return None
    try:
        program = _read(path, leaves)
        if program is None:
            program = jax.export.export(jax.jit(lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs))))(*leaves)
            _write(path, program.serialize())
        run = _compile(jax.jit(program.call).lower(*leaves))
    except Exception:  # noqa: BLE001 (anything export cannot carry, e.g. host callbacks: trace as usual)
        _write(refused, b"")
        return None
    return lambda *args: run(*jax.tree_util.tree_leaves(args))


def _read(path: Path, leaves):
    """The exported program at ``path`` if it is there, reads, and takes these arguments; else None."""
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    try:
        program = jax.export.deserialize(bytearray(blob))
    except Exception:  # noqa: BLE001 (a damaged or foreign file: export again)
        return None
    want = [(tuple(np.shape(x)), jnp.result_type(x)) for x in leaves]
    if [(tuple(a.shape), a.dtype) for a in program.in_avals] != want:
        return None
    return program


def _write(path: Path, blob) -> None:
    """Write ``blob`` atomically (another process may read the same file); a failure only loses the cache."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(bytes(blob))
        os.replace(tmp, path)
    except OSError:
        pass
