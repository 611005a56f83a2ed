"""Robust reading of users' photos: any common format and mode to RGB uint8, EXIF, bounded memory.

>>> from everybody.data.photo import collect_photos, read_photo
>>> for path, stem in collect_photos(["holiday/", "me.jpg"]):
...     photo = read_photo(path)          # photo.rgb (H, W, 3) uint8, photo.scale, photo.focal_px

Conventions:

- ``Photo.rgb`` is upright: the EXIF orientation (tags 1..8) is applied, so the array is what a
  photo viewer shows. ``original_size`` is (W, H) of the file *after* that rotation and before any
  downscaling; ``scale`` is the number of pixels of ``rgb`` per original pixel (<= 1), so a point
  (x, y) of ``rgb`` is at (x / scale, y / scale) in the original (pixel centres at (j + 0.5, i + 0.5),
  FORMAT.md).
- Transparent pixels (RGBA, LA, PA, palette with transparency) are composited over white
  (``ALPHA_BACKGROUND``): photos with alpha are cut-outs, usually shown on white.
- 16-bit and 32-bit integer grey levels are scaled to 8 bits by 255 / 65535 (rounded), never clipped;
  32-bit images with values outside 0..65535 and float images are min-max normalised. CMYK is
  converted with Pillow's plain formula (embedded ICC profiles are not applied).
- Large JPEGs are decoded at 1/2, 1/4 or 1/8 scale by the decoder itself (``Image.draft``), so an
  8000 x 8000 photo never occupies 8000 x 8000 x 3 bytes; the result is then resampled (Lanczos)
  until its longest side is at most ``max_side``. Images above ``max_pixels`` pixels (and above
  Pillow's own decompression-bomb limit, 2 x ``Image.MAX_IMAGE_PIXELS``, ~179 MP by default) are
  refused with a ``PhotoError``; other formats are decoded in full before resampling.
- Every problem is a ``PhotoError`` (a ``DataError``, hence a ``ValueError``) whose message is one
  line ``"<file>: <problem>"``; a missing file is a ``PhotoNotFound`` (also a ``FileNotFoundError``).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile, UnidentifiedImageError

from everybody.data.errors import DataError

__all__ = [
    "Photo",
    "PhotoError",
    "PhotoNotFound",
    "read_photo",
    "list_photos",
    "collect_photos",
    "photo_stem",
    "focal_px_from_exif",
    "PHOTO_EXTENSIONS",
    "MAX_PIXELS",
    "ALPHA_BACKGROUND",
]

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
MAX_PIXELS = 250_000_000  # refuse larger images (pixels of the file, before any downscaling)
ALPHA_BACKGROUND = (255, 255, 255)  # transparent pixels become white

# EXIF tags
_ORIENTATION = 0x0112
_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_XRES = 0xA20E
_FOCAL_PLANE_YRES = 0xA20F
_FOCAL_PLANE_UNIT = 0xA210
_PIXEL_X_DIM = 0xA002
_PIXEL_Y_DIM = 0xA003

_FULL_FRAME_DIAG_MM = math.hypot(36.0, 24.0)  # 43.27 mm: the 35 mm film frame is 36 x 24 mm
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # EXIF resolution units: inch, cm, (mm, um: extensions)
# plausible focal lengths in units of the image's longest side: a horizontal field of view of the
# longest side between ~2 degrees (0.5 / tan(1 deg) ~ 29) and ~136 degrees (0.2)
_FOCAL_RANGE = (0.2, 30.0)

_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


class PhotoError(DataError):
    """A photo that cannot be read. ``str(err)`` is one line: ``"<file>: <problem>"``."""

    def __init__(self, file: str | os.PathLike[str], problem: str) -> None:
        super().__init__(str(file), None, problem)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # type: ignore[override]
        return (type(self), (self.file, self.problem))


class PhotoNotFound(PhotoError, FileNotFoundError):
    """A photo path (file or folder) that does not exist."""

    def __init__(self, file: str | os.PathLike[str], problem: str = "no such file or folder") -> None:
        PhotoError.__init__(self, file, problem)

    def __str__(self) -> str:  # FileNotFoundError's __str__ would show errno formatting
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True, eq=False)  # eq=False: compared (and hashed) by identity, rgb being an array
class Photo:
    """An upright RGB photo and what is known about how it maps to the file.

    ``rgb``: (H, W, 3) uint8, EXIF orientation applied, longest side <= ``max_side`` of ``read_photo``.
    ``original_size``: (W, H) of the file after EXIF rotation, before downscaling.
    ``scale``: pixels of ``rgb`` per original pixel (<= 1): the ratio of the longest sides.
    ``focal_px``: focal length in pixels of ``rgb`` (from EXIF), or None when unknown or implausible.
    ``path``: the file read.
    """

    rgb: np.ndarray = field(repr=False)
    original_size: tuple[int, int]
    scale: float
    focal_px: float | None
    path: Path

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of ``rgb``."""
        return (int(self.rgb.shape[1]), int(self.rgb.shape[0]))

    def K(self) -> np.ndarray | None:
        """3x3 pinhole intrinsics of ``rgb`` (principal point at the centre), or None without a focal."""
        if self.focal_px is None:
            return None
        W, H = self.size
        f = self.focal_px
        return np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# reading


def read_photo(
    path: str | os.PathLike[str], max_side: int | None = 2048, max_pixels: int = MAX_PIXELS
) -> Photo:
    """Read an image file as an upright RGB ``Photo`` whose longest side is at most ``max_side``.

    ``max_side=None`` keeps the full resolution. Raises ``PhotoNotFound`` for a missing file and
    ``PhotoError`` (one line naming the file) for anything else: an empty, truncated, corrupt or
    unrecognised file, an unsupported mode, or more than ``max_pixels`` pixels.
    """
    p = Path(path)
    if max_side is not None and max_side < 1:
        raise ValueError(f"max_side must be >= 1 or None, got {max_side}")
    if not p.exists():
        raise PhotoNotFound(p, "file not found")
    if not p.is_file():
        raise PhotoError(p, "not a regular file")
    try:
        nbytes = p.stat().st_size
    except OSError as e:
        raise PhotoError(p, f"cannot read: {e.strerror or e}") from None
    if nbytes == 0:
        raise PhotoError(p, "empty file (0 bytes)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(p) as im:
                return _decode(im, p, max_side, max_pixels)
    except PhotoError:
        raise
    except UnidentifiedImageError:
        raise PhotoError(p, f"not an image or an unsupported format ({nbytes} bytes)") from None
    except Image.DecompressionBombError as e:
        raise PhotoError(p, f"too many pixels, refused as a possible decompression bomb: {e}") from None
    except MemoryError:
        raise PhotoError(p, "out of memory while decoding") from None
    except PermissionError:
        raise PhotoError(p, "permission denied") from None
    except (OSError, SyntaxError, ValueError, EOFError, IndexError, TypeError, KeyError) as e:
        raise PhotoError(p, f"cannot decode ({_reason(e)})") from None


def _reason(e: BaseException) -> str:
    msg = " ".join(str(e).split())
    low = msg.lower()
    if "truncated" in low or isinstance(e, EOFError):
        return f"truncated or incomplete file: {msg}" if msg else "truncated or incomplete file"
    if "broken" in low or "crc" in low or "checksum" in low or "corrupt" in low:
        return f"corrupt data: {msg}"
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _decode(im: Image.Image, p: Path, max_side: int | None, max_pixels: int) -> Photo:
    W0, H0 = im.size
    if W0 < 1 or H0 < 1:
        raise PhotoError(p, f"image has no pixels ({W0} x {H0})")
    if W0 * H0 > max_pixels:
        raise PhotoError(p, f"{W0} x {H0} = {W0 * H0 / 1e6:.0f} MP is more than the limit of "
                            f"{max_pixels / 1e6:.0f} MP")
    long0 = max(W0, H0)
    target_long = long0 if max_side is None else min(long0, int(max_side))

    # JPEG: let the decoder produce 1/2, 1/4 or 1/8 of the pixels (bounded memory and time)
    if target_long < long0 and im.format in ("JPEG", "MPO"):
        s = target_long / long0
        im.draft("RGB", (max(1, math.ceil(W0 * s)), max(1, math.ceil(H0 * s))))
    _load(im)  # before getexif(): for PNG that may load the pixels itself and hide decoding errors
    exif = _exif(im)
    orientation = exif.get(_ORIENTATION, 1) if exif is not None else 1
    orientation = orientation if isinstance(orientation, int) and 1 <= orientation <= 8 else 1
    rgb = _to_rgb(im, p)

    scale = 1.0
    if target_long < long0:
        s = target_long / long0
        size = (max(1, round(W0 * s)), max(1, round(H0 * s)))
        if rgb.size != size:
            rgb = rgb.resize(size, Image.Resampling.LANCZOS, reducing_gap=3.0)
        scale = max(size) / long0
    if orientation in _TRANSPOSE:
        rgb = rgb.transpose(_TRANSPOSE[orientation])
    original = (H0, W0) if orientation >= 5 else (W0, H0)
    arr = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    if arr.ndim != 3 or arr.shape[2] != 3:  # defensive: _to_rgb always gives RGB
        raise PhotoError(p, f"decoded to an unexpected shape {arr.shape}")
    f_orig = focal_px_from_exif(exif, (W0, H0)) if exif is not None else None
    focal = None if f_orig is None else f_orig * scale
    return Photo(rgb=arr, original_size=(int(original[0]), int(original[1])), scale=float(scale),
                 focal_px=focal, path=p)


def _load(im: Image.Image) -> None:
    """``im.load()`` that never pads a truncated file with grey (LOAD_TRUNCATED_IMAGES off)."""
    if ImageFile.LOAD_TRUNCATED_IMAGES:  # somebody turned it on globally: off for this decode
        ImageFile.LOAD_TRUNCATED_IMAGES = False
        try:
            im.load()
        finally:
            ImageFile.LOAD_TRUNCATED_IMAGES = True
    else:
        im.load()


def _exif(im: Image.Image) -> Image.Exif | None:
    try:
        return im.getexif()
    except Exception:  # noqa: BLE001 - a broken EXIF block must not make the photo unreadable
        return None


def _composite(rgba: Image.Image) -> Image.Image:
    bg = Image.new("RGB", rgba.size, ALPHA_BACKGROUND)
    bg.paste(rgba.convert("RGB"), mask=rgba.getchannel("A"))
    return bg


def _to_rgb(im: Image.Image, p: Path) -> Image.Image:
    """Any Pillow mode to 8-bit RGB (alpha composited over ``ALPHA_BACKGROUND``)."""
    mode = im.mode
    if mode == "RGB":
        return im
    if mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        return _composite(im.convert("RGBA"))
    if mode == "P":
        if "transparency" in im.info or im.palette is not None and im.palette.mode == "RGBA":
            return _composite(im.convert("RGBA"))
        return im.convert("RGB")
    if mode in ("1", "L", "CMYK", "YCbCr", "RGBX", "HSV"):
        return im.convert("RGB")
    if mode.startswith("I") or mode == "F":
        a = np.asarray(im)
        if a.ndim != 2:
            raise PhotoError(p, f"unsupported image mode {mode} with shape {a.shape}")
        g = _grey_to_8bit(a, mode)
        return Image.fromarray(np.repeat(g[:, :, None], 3, axis=2), "RGB")
    try:
        return im.convert("RGB")
    except (ValueError, OSError) as e:
        raise PhotoError(p, f"unsupported image mode {mode}: {e}") from None


def _grey_to_8bit(a: np.ndarray, mode: str) -> np.ndarray:
    """16/32-bit integer grey to uint8 (x 255 / 65535, rounded); float or out-of-range: min-max."""
    if a.dtype.kind in "ui":
        lo, hi = (int(a.min()), int(a.max())) if a.size else (0, 0)
        if mode.startswith("I;16") or (lo >= 0 and hi <= 65535):
            return ((a.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
        a = a.astype(np.float64)
    a = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    lo, hi = (float(a.min()), float(a.max())) if a.size else (0.0, 0.0)
    if lo >= 0.0 and hi <= 1.0 and a.dtype.kind == "f" and mode == "F":
        return np.round(a * 255.0).astype(np.uint8)
    if hi <= lo:
        return np.zeros(a.shape, np.uint8)
    return np.round((a - lo) * (255.0 / (hi - lo))).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# EXIF focal length


def _num(x: object) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]  # IFDRational, int, float, (num, den) are all handled
    except (TypeError, ValueError, ZeroDivisionError):
        if isinstance(x, tuple) and len(x) == 2:
            try:
                v = float(x[0]) / float(x[1])
            except (TypeError, ValueError, ZeroDivisionError):
                return None
        else:
            return None
    return v if math.isfinite(v) and v > 0 else None


def focal_px_from_exif(exif: Image.Exif | dict, size: tuple[int, int]) -> float | None:
    """Focal length in pixels of an image of ``size`` (W, H) as stored in the file, from its EXIF.

    Preferred: ``FocalLengthIn35mmFilm`` f35, the focal length that gives the same field of view
    on a 36 x 24 mm frame, compared along the diagonal: f_px = f35 * hypot(W, H) / 43.27. Else
    ``FocalLength`` (mm) times ``FocalPlaneXResolution`` (pixels per ``FocalPlaneResolutionUnit``),
    rescaled by the ratio of the longest sides to ``PixelXDimension`` / ``PixelYDimension`` when the
    file was resized after the camera wrote it. The first of the two that is plausible (a field of
    view of the longest side within ~2..136 degrees) is returned, else None (also when neither tag
    is present). The diagonal, and so the result, is invariant under the EXIF rotation.
    """
    W, H = size
    long_side = max(W, H)
    if long_side <= 0:
        return None
    try:
        sub = exif.get_ifd(_EXIF_IFD) if isinstance(exif, Image.Exif) else {}
    except Exception:  # noqa: BLE001 - broken sub-IFD
        sub = {}

    def tag(t: int) -> object:
        v = sub.get(t) if sub else None
        return exif.get(t) if v is None else v

    cands: list[float] = []
    f35 = _num(tag(_FOCAL_35MM))
    if f35 is not None:
        cands.append(f35 * math.hypot(W, H) / _FULL_FRAME_DIAG_MM)
    f_mm = _num(tag(_FOCAL_LENGTH))
    unit_tag = tag(_FOCAL_PLANE_UNIT)
    unit = _UNIT_MM.get(int(unit_tag) if isinstance(unit_tag, int) else 2)
    if f_mm is not None and unit is not None:
        xres, yres = _num(tag(_FOCAL_PLANE_XRES)), _num(tag(_FOCAL_PLANE_YRES))
        res = xres if xres is not None else yres
        if res is not None:
            f = f_mm * res / unit  # pixels of the image the camera wrote
            dims = [_num(tag(_PIXEL_X_DIM)), _num(tag(_PIXEL_Y_DIM))]
            if dims[0] is not None and dims[1] is not None:
                f *= long_side / max(dims[0], dims[1])
            cands.append(f)
    for f in cands:
        if _FOCAL_RANGE[0] * long_side <= f <= _FOCAL_RANGE[1] * long_side:
            return float(f)
    return None


# ----------------------------------------------------------------------------------------------
# finding photos and naming them


def _is_photo_name(name: str) -> bool:
    return name.lower().endswith(PHOTO_EXTENSIONS)


def collect_photos(inputs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str]) -> list[tuple[Path, str]]:
    """(path, stem) of every photo named by ``inputs``, in order, each file once, stems unique.

    A folder contributes its photos recursively (extensions ``PHOTO_EXTENSIONS``, any case; hidden
    files and folders, names starting with '.', skipped), sorted by their path relative to the
    folder; their stems are ``photo_stem(path, folder)``, e.g. ``sub/IMG_1``. A file is taken as
    given (it must have a photo extension, hidden or not) with the stem of its name. A file reached
    twice keeps its first place. Two photos with the same stem (``a.jpg`` and ``a.png``, or two
    inputs with a file of the same name) are told apart by appending the extension, then a
    counter: ``a``, ``a_png``, ``a_png_2``. Raises ``PhotoNotFound`` for an input that does not
    exist and ``PhotoError`` for a file input without a photo extension. An empty folder adds nothing.
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    found: list[tuple[Path, str]] = []
    seen: set[Path] = set()
    for inp in inputs:
        root = Path(inp)
        if not root.exists():
            raise PhotoNotFound(root)
        if root.is_dir():
            pairs = [(f, photo_stem(f, root)) for f in _walk(root)]
        elif root.is_file():
            if not _is_photo_name(root.name):
                raise PhotoError(root, f"not a photo file name (expected one of {' '.join(PHOTO_EXTENSIONS)})")
            pairs = [(root, photo_stem(root, root.parent))]
        else:
            raise PhotoError(root, "neither a file nor a folder")
        for f, stem in pairs:
            key = _identity(f)
            if key in seen:
                continue
            seen.add(key)
            found.append((f, stem))
    return _unique_stems(found)


def list_photos(inputs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str]) -> list[Path]:
    """Photo files named by ``inputs`` (files and/or folders), in the order of ``collect_photos``."""
    return [f for f, _ in collect_photos(inputs)]


def _identity(f: Path) -> Path:
    try:
        return f.resolve()
    except OSError:
        return f.absolute()


def _walk(root: Path) -> list[Path]:
    out: list[tuple[tuple[str, ...], Path]] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        rel = Path(dirpath).relative_to(root).parts
        for name in filenames:
            if name.startswith(".") or not _is_photo_name(name):
                continue
            f = Path(dirpath) / name
            if f.is_file():
                out.append(((*rel, name), f))
    out.sort(key=lambda t: t[0])
    return [f for _, f in out]


def _unique_stems(pairs: Iterable[tuple[Path, str]]) -> list[tuple[Path, str]]:
    pairs = list(pairs)
    counts: dict[str, int] = {}
    for _, s in pairs:
        counts[s] = counts.get(s, 0) + 1
    used: set[str] = set()
    out = []
    for f, s in pairs:
        stem = s
        if stem in used:  # the first keeps the plain stem; later ones get the extension, then a counter
            ext = re.sub(r"[^A-Za-z0-9]", "", f.suffix).lower() or "x"
            stem = f"{s}_{ext}"
            n = 2
            while stem in used or stem in counts:
                stem = f"{s}_{ext}_{n}"
                n += 1
        used.add(stem)
        out.append((f, stem))
    return out


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
_MAX_COMPONENT = 120


def photo_stem(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> str:
    """A stable, filesystem-safe stem for ``path`` relative to the folder ``root`` it came from.

    The relative path without its extension, '/'-separated: ``root/sub/IMG_1.jpg`` -> ``sub/IMG_1``
    (FORMAT.md stems may contain subfolders). Every character outside ``[A-Za-z0-9._-]`` in a
    component becomes '_', components '.' and '..' become '_' and '__', and a leading '-' or '.' becomes '_'; when
    anything had to change (or a component is longer than 120 characters, then shortened), 8 hex
    digits of the SHA-1 of the original relative path are appended to the last component, so that
    ``a b.jpg`` (``a_b-1b2c3d4e``) and ``a_b.jpg`` (``a_b``) stay distinct. The result depends only on
    the relative path, so reruns give the same stems. Raises ``ValueError`` if ``path`` is not
    inside ``root``.
    """
    p, r = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    try:
        rel = p.relative_to(r)
    except ValueError:
        raise ValueError(f"{path}: not inside {root}") from None
    parts = list(rel.parts)
    if not parts:
        raise ValueError(f"{path}: is the folder {root} itself, not a file in it")
    name = parts[-1]
    base, ext = os.path.splitext(name)
    parts[-1] = base if base else name
    changed = False
    safe = []
    for c in parts:
        s = _UNSAFE.sub("_", c)
        if s in ("", ".", ".."):
            s = "_" * max(len(s), 1)
        if s[0] in "-.":  # no option-like or hidden names
            s = "_" + s[1:]
        if len(s) > _MAX_COMPONENT:
            s = s[:_MAX_COMPONENT]
            changed = True
        changed |= s != c
        safe.append(s)
    if changed:
        digest = hashlib.sha1(rel.as_posix().encode("utf-8", "surrogateescape")).hexdigest()[:8]
        safe[-1] = f"{safe[-1]}-{digest}"
    return "/".join(safe)
