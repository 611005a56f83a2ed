"""Atomic file writes: data goes to a temporary file in the target's directory, then ``os.replace``.

A reader never sees a half-written file: it sees the old file or the new one. Writes are
byte-deterministic for the same content (JSON with sorted keys, npz with fixed zip timestamps,
PNG without metadata). ``fsync=True`` additionally flushes to disk before the rename (durability
across power loss); the default relies on the rename only (safe against process crashes).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "save_npz_atomic",
    "save_png_atomic",
    "json_dumps",
]

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (parent directories are created). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str, fsync: bool = False) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def json_dumps(obj: Any, indent: int | None = None) -> str:
    """Deterministic JSON: sorted keys, no NaN/inf (ValueError), UTF-8 text, trailing newline."""
    sep = (",", ":") if indent is None else (",", ": ")
    return (
        json.dumps(obj, sort_keys=True, indent=indent, separators=sep, allow_nan=False, ensure_ascii=False)
        + "\n"
    )


def atomic_write_json(
    path: str | os.PathLike[str], obj: Any, indent: int | None = None, fsync: bool = False
) -> Path:
    """Write ``obj`` as deterministic JSON (see ``json_dumps``) atomically."""
    return atomic_write_text(path, json_dumps(obj, indent=indent), fsync=fsync)


def npz_bytes(arrays: Mapping[str, Any], compress: bool = False) -> bytes:
    """Encode arrays as .npz bytes readable by ``np.load(allow_pickle=False)``.

    Strings become 0-d unicode arrays; object arrays are refused. Entries are written in the
    given key order with a fixed timestamp, so equal content gives equal bytes.
    """
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method, allowZip64=True) as zf:
        for key, value in arrays.items():
            arr = np.asarray(value)
            if arr.dtype == object:
                raise ValueError(f"npz: key {key!r}: object arrays are not allowed (use str or numbers)")
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, arr, allow_pickle=False)
    return buf.getvalue()


def save_npz_atomic(
    path: str | os.PathLike[str], arrays: Mapping[str, Any], compress: bool = False, fsync: bool = False
) -> Path:
    """Save a dict of arrays (numbers or str) as .npz atomically and deterministically."""
    return atomic_write_bytes(path, npz_bytes(arrays, compress=compress), fsync=fsync)


def png_bytes(image: np.ndarray) -> bytes:
    """Encode uint8 (H, W) as an 8-bit one-channel PNG (mode "L") or (H, W, 3) as RGB."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"png: expected uint8 array, got {arr.dtype}")
    if arr.ndim == 2:
        img = Image.fromarray(np.ascontiguousarray(arr))  # uint8 2-D -> mode "L"
    elif arr.ndim == 3 and arr.shape[2] in (3, 4):
        img = Image.fromarray(np.ascontiguousarray(arr))
    else:
        raise ValueError(f"png: expected (H, W) or (H, W, 3) uint8, got shape {arr.shape}")
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=3)  # 2x faster to encode than 6, files about 10 % larger
    return buf.getvalue()


def save_png_atomic(path: str | os.PathLike[str], image: np.ndarray, fsync: bool = False) -> Path:
    """Save a uint8 (H, W) label map / grey image (mode "L") or (H, W, 3) RGB image as PNG atomically."""
    return atomic_write_bytes(path, png_bytes(image), fsync=fsync)
