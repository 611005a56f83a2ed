"""Reading a user's licensed SMPL model file (``.pkl`` or ``.npz``) and companion COCO regressors.

Official ``.pkl`` files are Python-2 pickles that hold ``chumpy`` arrays and scipy sparse
matrices; they are read with the project's allow-list unpickler (``everybody.safe_pickle``), with
``chumpy.*`` mapped to an inert stand-in, so chumpy is not needed and nothing a file names is
ever executed. ``.npz`` files with the same keys are read without ``allow_pickle``.

``read_smpl_file`` returns float64 / int64 numpy arrays in canonical layouts and raises
``SMPLFileError`` naming the file and the key of anything missing or malformed.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from everybody.body.keypoints import COCO17_NAMES
from everybody.safe_pickle import SafeUnpickler, safe_load_npz

__all__ = [
    "NUM_SMPL_JOINTS",
    "NUM_BETAS",
    "NUM_POSE_BASIS",
    "SMPL_GENDERS",
    "SMPLFileError",
    "SMPLUnpickler",
    "resolve_model_path",
    "read_smpl_file",
    "read_coco_regressor",
]

NUM_SMPL_JOINTS = 24
NUM_BETAS = 10
NUM_POSE_BASIS = 9 * (NUM_SMPL_JOINTS - 1)  # 207
SMPL_GENDERS = ("neutral", "male", "female")
_REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")


class SMPLFileError(ValueError):
    """A SMPL model file (or a companion regressor file) is missing, unreadable or malformed."""


class _ChumpyStandIn:
    """Inert stand-in for pickled ``chumpy`` objects: keeps the pickled state, exposes the array."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._state: Any = None

    def __setstate__(self, state: Any) -> None:
        self._state = state

    def array(self) -> np.ndarray | None:
        state = self._state
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = state[1]  # (slotstate, dictstate) form
        if isinstance(state, dict):
            if "x" in state:
                return _to_numpy(state["x"])
            for value in state.values():
                if isinstance(value, np.ndarray) and value.size > 1:
                    return value
        return None


class SMPLUnpickler(SafeUnpickler):
    """The allow-list unpickler with ``chumpy.*`` mapped to an inert stand-in (chumpy is not needed)."""

    stand_ins = {"chumpy": _ChumpyStandIn}


def _to_numpy(value: Any) -> Any:
    """Chumpy stand-ins, scipy sparse matrices and 0-d object arrays -> numpy arrays (others unchanged)."""
    if isinstance(value, _ChumpyStandIn):
        return value.array()
    if isinstance(value, np.ndarray) and value.dtype == object and value.ndim == 0:
        return _to_numpy(value.item())
    if hasattr(value, "toarray") and hasattr(value, "nnz"):  # scipy sparse
        return np.asarray(value.toarray())
    return value


def resolve_model_path(model_path: str | Path, gender: str) -> Path:
    """The model file itself, or the file for ``gender`` in a folder (also under ``smpl/``):
    ``SMPL_<GENDER>``, ``smpl_<gender>`` or the official ``basicModel_*`` name, ``.pkl`` or ``.npz``."""
    path = Path(model_path).expanduser()
    if path.is_dir():
        stems = (f"SMPL_{gender.upper()}", f"smpl_{gender}", f"basicModel_{gender[0]}_lbs_10_207_0_v1.0.0")
        if gender == "neutral":
            stems += ("basicModel_neutral_lbs_10_207_0_v1.0.0",)
        for folder in (path, path / "smpl"):
            for stem in stems:
                for ext in (".pkl", ".npz"):
                    if (folder / f"{stem}{ext}").is_file():
                        return folder / f"{stem}{ext}"
        raise FileNotFoundError(
            f"{path}: no SMPL model file for gender {gender!r} (looked for {stems[0]}.pkl/.npz)"
        )
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SMPL model file not found")
    return path


def read_smpl_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate a SMPL model file; returns float64/int64 numpy arrays in canonical layouts.

    Keys: v_template (N, 3), shapedirs (N, 3, 10) (more betas are cut), posedirs (N, 3, 207) (a
    (207, 3N) layout is converted), J_regressor (24, N) (sparse is densified), weights (N, 24),
    kintree_table (2, 24), f (F, 3), parents (24,). Raises ``SMPLFileError`` naming the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SMPL model file not found")
    try:
        if path.suffix == ".npz":
            raw: dict[str, Any] = safe_load_npz(path)  # object arrays via the allow-list unpickler
        else:
            with open(path, "rb") as fh:
                raw = SMPLUnpickler(fh, encoding="latin1").load()
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, AttributeError, ImportError, KeyError,
            TypeError, zipfile.BadZipFile) as exc:  # fmt: skip
        raise SMPLFileError(f"{path}: cannot read SMPL model file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(raw, dict):
        raise SMPLFileError(f"{path}: expected a dict of SMPL arrays, got {type(raw).__name__}")

    out: dict[str, np.ndarray] = {}
    for key in _REQUIRED_KEYS:
        if key not in raw:
            raise SMPLFileError(f"{path}: missing key {key!r}")
        value = _to_numpy(raw[key])
        try:
            arr = np.asarray(value)
            if arr.dtype == object:
                raise TypeError("object array")
            arr = arr.astype(np.int64 if key in ("kintree_table", "f") else np.float64)
        except (TypeError, ValueError) as exc:
            raise SMPLFileError(
                f"{path}: key {key!r} is not a numeric array ({type(value).__name__})"
            ) from exc
        out[key] = arr

    def bad(key: str, expected: str) -> SMPLFileError:
        return SMPLFileError(f"{path}: key {key!r} has shape {out[key].shape}, expected {expected}")

    vt = out["v_template"]
    if vt.ndim != 2 or vt.shape[1] != 3 or vt.shape[0] < 4:
        raise bad("v_template", "(N, 3)")
    n = vt.shape[0]
    sd = out["shapedirs"]
    if sd.ndim != 3 or sd.shape[:2] != (n, 3) or sd.shape[2] < NUM_BETAS:
        raise bad("shapedirs", f"({n}, 3, >={NUM_BETAS})")
    out["shapedirs"] = sd[:, :, :NUM_BETAS]
    pd = out["posedirs"]
    if pd.shape == (n, 3, NUM_POSE_BASIS):
        pass
    elif pd.shape == (NUM_POSE_BASIS, 3 * n):
        out["posedirs"] = pd.reshape(NUM_POSE_BASIS, n, 3).transpose(1, 2, 0)
    else:
        raise bad("posedirs", f"({n}, 3, {NUM_POSE_BASIS}) or ({NUM_POSE_BASIS}, {3 * n})")
    if out["J_regressor"].shape != (NUM_SMPL_JOINTS, n):
        raise bad("J_regressor", f"({NUM_SMPL_JOINTS}, {n})")
    if out["weights"].shape != (n, NUM_SMPL_JOINTS):
        raise bad("weights", f"({n}, {NUM_SMPL_JOINTS})")
    if out["kintree_table"].shape != (2, NUM_SMPL_JOINTS):
        raise bad("kintree_table", f"(2, {NUM_SMPL_JOINTS})")
    f = out["f"]
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise bad("f", "(F, 3)")
    if f.min() < 0 or f.max() >= n:
        raise SMPLFileError(f"{path}: key 'f' has vertex indices outside [0, {n})")
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights"):
        if not np.isfinite(out[key]).all():
            raise SMPLFileError(f"{path}: key {key!r} has non-finite values")
    out["parents"] = _parents_from_kintree(path, out["kintree_table"])
    return out


def _parents_from_kintree(path: Path, kintree: np.ndarray) -> np.ndarray:
    """(24,) parent ids (-1 for the root) from SMPL's kintree_table (row 0 parents, row 1 joint ids)."""
    ids = kintree[1]
    if sorted(ids.tolist()) != list(range(NUM_SMPL_JOINTS)):
        raise SMPLFileError(f"{path}: key 'kintree_table' row 1 is not a permutation of 0..23")
    parents = np.empty(NUM_SMPL_JOINTS, dtype=np.int64)
    parents[ids] = kintree[0]
    root = int(ids[0])
    parents[root] = -1  # stored as 2**32 - 1 in the official files
    if root != 0 or any(not (0 <= parents[j] < j) for j in range(1, NUM_SMPL_JOINTS)):
        raise SMPLFileError(
            f"{path}: key 'kintree_table' is not a tree rooted at joint 0 with parents before children"
        )
    return parents


def read_coco_regressor(path: str | Path, num_vertices: int) -> np.ndarray:
    """A (17, N) COCO-order vertex regressor from ``.npy``, or ``.npz`` (one array or key
    ``coco_regressor``), read without ``allow_pickle``; float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: COCO regressor file not found")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "coco_regressor" in z.files:
                    key = "coco_regressor"
                elif len(z.files) == 1:
                    key = z.files[0]
                else:
                    raise SMPLFileError(
                        f"{path}: expected one array or a 'coco_regressor' key, found {z.files}"
                    )
                arr = np.asarray(z[key], dtype=np.float64)
        else:
            arr = np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise SMPLFileError(f"{path}: cannot read COCO regressor ({exc})") from exc
    if arr.shape != (len(COCO17_NAMES), num_vertices):
        raise SMPLFileError(f"{path}: COCO regressor has shape {arr.shape}, expected (17, {num_vertices})")
    if not np.isfinite(arr).all():
        raise SMPLFileError(f"{path}: COCO regressor has non-finite values")
    return arr
