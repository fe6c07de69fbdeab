"""Image files: write and read ``(H, W, 3)`` renders as PNG, OpenEXR or NumPy ``.npy``.

Renders are linear radiance (DESIGN.md, "Units"), so the format decides what is
kept:

=========  ==============================================================
``.png``   display only: clipped to [0, 1], sRGB-encoded, 8 bits per channel
``.exr``   linear float32 (written and read through Mitsuba's ``Bitmap``)
``.npy``   linear float32 (NumPy)
=========  ==============================================================

``srgb_encode`` / ``srgb_decode`` are the exact piecewise transfer function of
IEC 61966-2-1 (a linear segment below 0.0031308, a 2.4 power above), not the
``x ** (1 / 2.2)`` approximation: the two differ by up to ~10 8-bit levels in
the shadows, which is where a fit to a PNG target would feel it.

Every write goes to a temporary file in the destination folder and is then
renamed over the destination (``os.replace``), so a crash or a full disk never
leaves a half-written image under the final name.

Neighbours: cli/ (the commands that write and read images), results.py (JSON
result files, through ``atomic_output``), render/ (what makes the images).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings

import jax
import numpy as np

from .._validate import validate_image

__all__ = [
    "write_figure",
    "write_image",
    "read_image",
    "srgb_encode",
    "srgb_decode",
    "atomic_output",
    "to_srgb8",
    "check_extension",
    "EXTENSIONS",
]

#: Supported file extensions (lower case, with the dot).
EXTENSIONS = (".png", ".exr", ".npy")

# IEC 61966-2-1 constants. The decode threshold 0.04045 is the standard's, not
# 12.92 * 0.0031308 = 0.040449936; the two pieces of the curve meet to ~1e-9
# there, so the pair is still an inverse to well below float32 resolution.
_LINEAR_CUTOFF = 0.0031308
_ENCODED_CUTOFF = 0.04045
_SLOPE = 12.92
_A = 0.055
_GAMMA = 2.4


def _namespace(x):
    """``jax.numpy`` for JAX arrays and tracers (so the curves differentiate), else NumPy."""
    return jax.numpy if isinstance(x, jax.Array) else np


def srgb_encode(linear):
    """Linear values -> sRGB-encoded values (IEC 61966-2-1), elementwise, no clipping.

    ``12.92 x`` for ``x <= 0.0031308``, else ``1.055 x^(1/2.4) - 0.055``. Values
    outside [0, 1] follow the same two pieces (negatives stay on the linear one);
    clip first for display. The power's argument is clamped to the cutoff so the
    branch not taken stays finite and so do gradients through ``jnp.where``.
    """
    xp = _namespace(linear)
    x = xp.asarray(linear)
    if not xp.issubdtype(x.dtype, xp.floating):
        x = x.astype(xp.float64 if xp is np else float)
    power = (1.0 + _A) * xp.maximum(x, _LINEAR_CUTOFF) ** (1.0 / _GAMMA) - _A
    return xp.where(x <= _LINEAR_CUTOFF, _SLOPE * x, power)


def srgb_decode(encoded):
    """sRGB-encoded values -> linear values (IEC 61966-2-1), the inverse of ``srgb_encode``.

    ``y / 12.92`` for ``y <= 0.04045``, else ``((y + 0.055) / 1.055)^2.4``.
    """
    xp = _namespace(encoded)
    y = xp.asarray(encoded)
    if not xp.issubdtype(y.dtype, xp.floating):
        y = y.astype(xp.float64 if xp is np else float)
    power = ((xp.maximum(y, _ENCODED_CUTOFF) + _A) / (1.0 + _A)) ** _GAMMA
    return xp.where(y <= _ENCODED_CUTOFF, y / _SLOPE, power)


def check_extension(path) -> str:
    """The lower-case extension of ``path`` if it is a supported image format, else ``ValueError``."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in EXTENSIONS:
        shown = repr(ext) if ext else "no extension"
        raise ValueError(
            f"unsupported image format {shown} in {os.fspath(path)!r}; supported: {', '.join(EXTENSIONS)}"
        )
    return ext


def _umask() -> int:
    # The only portable way to read the umask is to set it; done once per write.
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path):
    """Yield a temporary path next to ``path`` (same extension); on success rename it over ``path``.

    The temporary file lives in the destination folder so that ``os.replace`` is a
    rename on one file system (atomic on POSIX). On any error the temporary file is
    removed and ``path`` is left as it was. A ``path`` that is a symbolic link is
    written through, to the file it points to (the link stays); a file that exists
    keeps its permission bits, and a new one gets those a plain ``open()`` would.
    """
    path = os.path.realpath(os.fspath(path))  # through a symlink: replace its target, not the link
    folder, name = os.path.split(path)
    ext = os.path.splitext(name)[1]
    try:
        mode = os.stat(path).st_mode & 0o7777
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    if not os.path.isdir(folder or "."):
        raise FileNotFoundError(f"cannot write {path!r}: its folder {folder!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=f".tmp{ext}", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, mode)  # mkstemp makes the file 0600
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def write_figure(fig, path, axes=(), title=None, fontsize=10) -> None:
    """A matplotlib figure of image panels written as PNG at ``path`` (atomically).

    ``axes`` lose their ticks (they show images); ``title`` becomes the suptitle.
    """
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=fontsize)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png")


def _mitsuba():
    """Mitsuba with *some* variant set (``scalar_rgb`` if the process has chosen none)."""
    # Mitsuba on first use: only EXR files need it, and importing it costs seconds
    import mitsuba as mi

    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    return mi


def to_srgb8(image) -> np.ndarray:
    """Linear ``(H, W, 3)`` -> display ``uint8``: clip to [0, 1], sRGB-encode, round to 8 bits."""
    encoded = srgb_encode(np.clip(validate_image(image, "image", np.float32).astype(np.float64), 0.0, 1.0))
    return np.round(encoded * 255.0).astype(np.uint8)


def write_image(path, image) -> str:
    """Write ``image`` (linear ``(H, W, 3)``) to ``path``; the extension picks the format.

    ``.png``: clipped to [0, 1], sRGB-encoded, 8-bit (pillow); lossy, for looking at.
    ``.exr``: linear float32 RGB (Mitsuba's ``Bitmap``). ``.npy``: linear float32.

    Raises ``ValueError`` for an unsupported extension, a wrong shape or NaN/inf
    values (checked before anything is written), ``OSError`` if the folder is
    missing or unwritable. Returns ``path`` as a string.
    """
    path = os.fspath(path)
    ext = check_extension(path)
    arr = validate_image(image, "image", np.float32)
    with atomic_output(path) as tmp:
        if ext == ".png":
            from PIL import Image  # pillow: for PNG files only

            Image.fromarray(to_srgb8(arr)).save(tmp, format="PNG")
        elif ext == ".exr":
            mi = _mitsuba()
            mi.Bitmap(np.ascontiguousarray(arr, dtype=np.float32)).write(tmp)
        else:
            with open(tmp, "wb") as f:
                np.save(f, arr, allow_pickle=False)
    return path


#: The first bytes of each format's files (PNG's signature, OpenEXR's magic number, numpy's .npy header).
_MAGIC = {".png": (b"\x89PNG\r\n\x1a\n", "a PNG"), ".exr": (b"\x76\x2f\x31\x01", "an OpenEXR image"),
          ".npy": (b"\x93NUMPY", "an .npy array")}


def _check_magic(path, ext):
    """A ValueError unless the file at ``path`` starts as files of its extension do (not a misleading reader error)."""
    magic, what = _MAGIC[ext]
    with open(path, "rb") as f:
        head = f.read(len(magic))
    if head != magic:
        raise ValueError(
            f"{path!r} is not {what}: it does not start with the format's header "
            f"({'the file is empty' if not head else 'the file is damaged, or another format under this name'})"
        )


def read_image(path) -> np.ndarray:
    """Read an image written by ``write_image`` (or any RGB PNG/EXR) as linear float32 ``(H, W, 3)``.

    PNG values are sRGB-decoded back to linear; they carry only 8 bits and were
    clipped to [0, 1] on writing, so a warning says so (use ``.exr`` or ``.npy``
    for fitting targets). EXR alpha channels are dropped, grey images replicated
    to RGB. An ``.npy`` must hold floating-point values: integer pixel counts are
    refused, not taken as radiance.
    """
    path = os.fspath(path)
    ext = check_extension(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such image file: {path!r}")
    _check_magic(path, ext)
    if ext == ".png":
        from PIL import Image  # pillow: for PNG files only

        with Image.open(path) as im:
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                bits, scale, arr = 16, 65535.0, np.asarray(im, dtype=np.float64)
            else:
                bits, scale, arr = 8, 255.0, np.asarray(im.convert("RGB"), dtype=np.float64)
        warnings.warn(
            f"{path}: a PNG holds {bits}-bit sRGB values clipped to [0, 1]; decoded to linear, "
            f"it is quantised to {2**bits} sRGB levels and loses everything above 1. "
            "Use .exr or .npy for quantitative work.",
            UserWarning,
            stacklevel=2,
        )
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=-1)
        return srgb_decode(arr / scale).astype(np.float32)
    if ext == ".exr":
        mi = _mitsuba()
        try:
            bitmap = mi.Bitmap(path)
        except RuntimeError as e:  # a damaged file: Mitsuba's reader says where it gave up
            raise ValueError(f"{path!r} is not a readable OpenEXR image (Mitsuba's reader: {e})") from e
        bitmap = bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
        return np.array(bitmap, dtype=np.float32).reshape(bitmap.height(), bitmap.width(), 3)
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{path!r} holds an array of shape {arr.shape}, not an (H, W, 3) image")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(
            f"{path!r} holds {arr.dtype} values; an .npy image is linear radiance in floating point. For 8- or "
            "16-bit pixels divide by 255 (or 65535) and undo the sRGB curve (diffshade.io.srgb_decode), or save a PNG"
        )
    return arr.astype(np.float32)
