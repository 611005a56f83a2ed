"""The ground-truth / fit npz schema of FORMAT.md (``gt/<stem>.npz``, ``fits/<stem>.npz``) and its ``params``.

Keys: ``joints3d`` (17, 3), ``vertices`` (N, 3), ``rest_vertices`` (N, 3), ``K`` (3, 3), all
float32 metres / pixels in the camera frame (OpenCV: x right, y down, z forward);
``body_model`` str; ``params`` and the optional ``anthropometry`` as deterministic JSON text.
``gt_arrays`` validates content for writing, ``write_gt`` writes it, ``read_gt`` reads and checks
a file; ``parse_params`` reads the Anny parameters (pose, shape, translation) from ``params``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from everybody.data.annotations import NUM_KEYPOINTS, check_K
from everybody.data.errors import DataError, DataFileNotFound
from everybody.io_utils import json_dumps, save_npz_atomic

__all__ = [
    "GT_ARRAY_KEYS",
    "GT_STR_KEYS",
    "GT_OPTIONAL_STR_KEYS",
    "to_numpy",
    "float_array",
    "gt_arrays",
    "write_gt",
    "read_gt",
    "parse_params",
]

GT_ARRAY_KEYS = ("joints3d", "vertices", "rest_vertices", "K")
GT_STR_KEYS = ("body_model", "params")
GT_OPTIONAL_STR_KEYS = ("anthropometry",)


def to_numpy(x: Any) -> np.ndarray:
    """A numpy view of an array-like (torch tensors are detached and moved to the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def float_array(x: Any, shape: tuple[int | None, ...], file: str, field: str) -> np.ndarray:
    """``x`` as finite float32 of ``shape`` (None: any length); DataError naming ``field`` otherwise."""
    arr = to_numpy(x)
    if arr.dtype.kind not in "fiu" or arr.dtype == bool:
        raise DataError(file, field, f"expected float32 numbers, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise DataError(file, field, f"expected shape {want}, got {tuple(arr.shape)}")
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise DataError(file, field, f"contains {int((~np.isfinite(arr)).sum())} NaN/inf values")
    return arr


def gt_arrays(
    joints3d: Any,
    vertices: Any,
    rest_vertices: Any,
    body_model: str,
    params: Mapping[str, Any] | str,
    K: Any,
    anthropometry: Mapping[str, Any] | str | None = None,
    extra: Mapping[str, Any] | None = None,
    file: str = "gt",
) -> dict[str, np.ndarray]:
    """Validate ground-truth / fit content and return the npz arrays of FORMAT.md's schema.

    Arrays are numpy or torch, cast to float32; ``params``/``anthropometry`` are dicts (or JSON
    text) stored as deterministic JSON text; ``extra`` adds extension arrays (not schema keys).
    """
    out: dict[str, np.ndarray] = {
        "joints3d": float_array(joints3d, (NUM_KEYPOINTS, 3), file, "joints3d"),
        "vertices": float_array(vertices, (None, 3), file, "vertices"),
        "rest_vertices": float_array(rest_vertices, (None, 3), file, "rest_vertices"),
    }
    if out["vertices"].shape != out["rest_vertices"].shape:
        raise DataError(
            file, "rest_vertices", f"shape {out['rest_vertices'].shape} != vertices {out['vertices'].shape}"
        )
    out["K"] = check_K(float_array(K, (3, 3), file, "K"), file, "K")
    if not isinstance(body_model, str) or not body_model:
        raise DataError(file, "body_model", f"expected a non-empty string, got {body_model!r}")
    out["body_model"] = np.array(body_model)
    out["params"] = np.array(_json_text(params, file, "params"))
    if anthropometry is not None:
        out["anthropometry"] = np.array(_json_text(anthropometry, file, "anthropometry"))
    for key, val in (extra or {}).items():
        if key in out or key in GT_ARRAY_KEYS + GT_STR_KEYS + GT_OPTIONAL_STR_KEYS:
            raise DataError(file, f"extra.{key}", "clashes with a schema key")
        arr = to_numpy(val)
        if arr.dtype == object:
            raise DataError(file, f"extra.{key}", "object arrays are not allowed")
        out[key] = arr
    return out


def _json_text(value: Mapping[str, Any] | str, file: str, field: str) -> str:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as e:
            raise DataError(file, field, f"invalid JSON text: {e.msg}") from None
    if not isinstance(value, Mapping):
        raise DataError(file, field, f"expected a JSON object (dict), got {type(value).__name__}")
    try:
        return json_dumps(dict(value)).rstrip("\n")
    except (TypeError, ValueError) as e:
        raise DataError(file, field, f"not JSON-serialisable: {e}") from None


def write_gt(
    path: str | os.PathLike[str],
    joints3d: Any,
    vertices: Any,
    rest_vertices: Any,
    body_model: str,
    params: Mapping[str, Any] | str,
    K: Any,
    anthropometry: Mapping[str, Any] | str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Validate and write a ground-truth / fit npz (FORMAT.md schema) atomically and deterministically."""
    arrays = gt_arrays(
        joints3d, vertices, rest_vertices, body_model, params, K, anthropometry, extra, file=str(path)
    )
    return save_npz_atomic(path, arrays)


def read_gt(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate a ground-truth / fit npz.

    Returns ``joints3d`` (17, 3), ``vertices`` (N, 3), ``rest_vertices`` (N, 3), ``K`` (3, 3) as
    float32 arrays, ``body_model`` str, ``params`` dict, ``anthropometry`` dict or None, plus any
    extension arrays unchanged.
    """
    path = Path(path)
    file = str(path)
    if not path.is_file():
        raise DataFileNotFound(file, None)
    with open(path, "rb") as fh:
        if fh.read(4) not in (b"PK\x03\x04", b"PK\x05\x06"):
            raise DataError(file, None, "not a valid npz file (no zip header)")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except ValueError as e:
        raise DataError(file, None, f"cannot read npz without pickle: {e}") from None
    except (OSError, EOFError) as e:
        raise DataError(file, None, f"not a valid npz file: {e}") from None
    except Exception as e:  # zipfile.BadZipFile and friends
        raise DataError(file, None, f"not a valid npz file: {type(e).__name__}: {e}") from None
    for key in GT_ARRAY_KEYS + GT_STR_KEYS:
        if key not in raw:
            raise DataError(file, key, "missing")
    out: dict[str, Any] = {
        "joints3d": float_array(raw["joints3d"], (NUM_KEYPOINTS, 3), file, "joints3d"),
        "vertices": float_array(raw["vertices"], (None, 3), file, "vertices"),
        "rest_vertices": float_array(raw["rest_vertices"], (None, 3), file, "rest_vertices"),
    }
    if out["vertices"].shape != out["rest_vertices"].shape:
        raise DataError(
            file, "rest_vertices", f"shape {out['rest_vertices'].shape} != vertices {out['vertices'].shape}"
        )
    out["K"] = check_K(float_array(raw["K"], (3, 3), file, "K"), file, "K")
    out["body_model"] = _read_str(raw["body_model"], file, "body_model")
    out["params"] = _read_json_str(raw["params"], file, "params")
    out["anthropometry"] = (
        _read_json_str(raw["anthropometry"], file, "anthropometry") if "anthropometry" in raw else None
    )
    for key, val in raw.items():
        if key not in out:
            out[key] = val
    return out


def _read_str(arr: np.ndarray, file: str, field: str) -> str:
    if arr.dtype.kind != "U" or arr.size != 1:
        raise DataError(
            file, field, f"expected a unicode string (0-d array), got dtype {arr.dtype} shape {arr.shape}"
        )
    return str(arr.reshape(()))


def _read_json_str(arr: np.ndarray, file: str, field: str) -> dict[str, Any]:
    text = _read_str(arr, file, field)
    try:
        val = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(file, field, f"invalid JSON text: {e.msg}") from None
    if not isinstance(val, dict):
        raise DataError(file, field, f"expected a JSON object, got {type(val).__name__}")
    return val


def parse_params(
    params: Mapping[str, Any], shape_names: Sequence[str], num_joints: int, file: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anny parameters of a record's ``params``: pose (num_joints, 3) axis-angle, shape (S,) in the
    order of ``shape_names``, transl (3,) metres (NaN when absent), all float32; DataError otherwise."""
    try:
        pose = np.asarray(params["pose"], dtype=np.float32)
    except KeyError:
        raise DataError(file, "params.pose", "missing") from None
    except (TypeError, ValueError):
        raise DataError(file, "params.pose", "expected a list of [x, y, z] axis-angle rows") from None
    if pose.shape != (num_joints, 3):
        raise DataError(file, "params.pose", f"expected ({num_joints}, 3), got {pose.shape}")
    shape = params.get("shape")
    if not isinstance(shape, dict):
        raise DataError(file, "params.shape", "expected a JSON object name -> value")
    missing = [n for n in shape_names if n not in shape]
    if missing:
        raise DataError(file, "params.shape", f"missing {missing}")
    shp = np.asarray([shape[n] for n in shape_names], dtype=np.float32)
    transl = np.asarray(params.get("transl", [np.nan] * 3), dtype=np.float32).reshape(-1)
    if transl.shape != (3,):
        raise DataError(file, "params.transl", f"expected 3 numbers, got {transl.shape}")
    if not (np.isfinite(pose).all() and np.isfinite(shp).all()):
        raise DataError(file, "params", "contains NaN or inf")
    return pose, shp, transl
