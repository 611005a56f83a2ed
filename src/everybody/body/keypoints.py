"""Keypoint conventions: COCO-17 (the project's contract), LSP-14, MPII-16, OpenPose BODY_25, BlazePose-33.

Every format is a tuple of canonical joint names (snake_case, ``left_``/``right_``
prefix = the subject's left/right). Conversion between formats matches joints by
canonical name, so only joints that denote the same anatomical point correspond;
the native names of each format are given next to the canonical ones below.
Distinct points keep distinct names: LSP "neck" / MPII "upper neck" (top of the
neck) is ``upper_neck``, OpenPose "Neck" (between the shoulders) is ``neck``,
MPII "thorax" is ``thorax``, OpenPose "MidHip" is ``mid_hip`` and MPII
"pelvis" is ``pelvis``.

``convert(kps, src, dst)`` works on numpy arrays and torch tensors of shape
(..., K, C) (C = 2, 3 or more, e.g. x, y, confidence or x, y, z, v); joints of
``dst`` that ``src`` lacks are all-zero rows (so their confidence / visibility
is 0) and flagged in the returned ``valid`` mask.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np

# ----------------------------------------------------------------------------------------------
# Formats
# ----------------------------------------------------------------------------------------------

COCO17_NAMES: tuple[str, ...] = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
)

# COCO's standard 19 limb pairs, 1-based as in the COCO annotation JSON ("skeleton").
COCO17_SKELETON: tuple[tuple[int, int], ...] = (
    (16, 14),
    (14, 12),
    (17, 15),
    (15, 13),
    (12, 13),
    (6, 12),
    (7, 13),
    (6, 7),
    (6, 8),
    (7, 9),
    (8, 10),
    (9, 11),
    (2, 3),
    (1, 2),
    (1, 3),
    (2, 4),
    (3, 5),
    (4, 6),
    (5, 7),
)

# LSP-14 (Johnson & Everingham) order.
LSP14_NAMES: tuple[str, ...] = (
    "right_ankle",
    "right_knee",
    "right_hip",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_wrist",
    "right_elbow",
    "right_shoulder",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "upper_neck",  # LSP "neck"
    "head_top",  # LSP "head top"
)

# MPII-16 order.
MPII16_NAMES: tuple[str, ...] = (
    "right_ankle",
    "right_knee",
    "right_hip",
    "left_hip",
    "left_knee",
    "left_ankle",
    "pelvis",
    "thorax",
    "upper_neck",
    "head_top",
    "right_wrist",
    "right_elbow",
    "right_shoulder",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
)

# OpenPose BODY_25 order (native: Nose, Neck, RShoulder, ..., RHeel).
BODY25_NAMES: tuple[str, ...] = (
    "nose",
    "neck",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "mid_hip",
    "right_hip",
    "right_knee",
    "right_ankle",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_eye",
    "left_eye",
    "right_ear",
    "left_ear",
    "left_big_toe",
    "left_small_toe",
    "left_heel",
    "right_big_toe",
    "right_small_toe",
    "right_heel",
)

# MediaPipe BlazePose-33 order (native names are already snake_case).
BLAZEPOSE33_NAMES: tuple[str, ...] = (
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
)

FORMATS: dict[str, tuple[str, ...]] = {
    "coco": COCO17_NAMES,
    "lsp": LSP14_NAMES,
    "mpii": MPII16_NAMES,
    "body25": BODY25_NAMES,
    "blazepose": BLAZEPOSE33_NAMES,
}

_ALIASES: dict[str, str] = {
    "coco17": "coco",
    "coco-17": "coco",
    "lsp14": "lsp",
    "lsp-14": "lsp",
    "mpii16": "mpii",
    "mpii-16": "mpii",
    "openpose": "body25",
    "body_25": "body25",
    "openpose_body25": "body25",
    "blazepose33": "blazepose",
    "blazepose-33": "blazepose",
    "mediapipe": "blazepose",
}


def canonical_format(name: str) -> str:
    """The canonical key of a keypoint format ("coco", "lsp", "mpii", "body25", "blazepose")."""
    key = name.lower()
    key = _ALIASES.get(key, key)
    if key not in FORMATS:
        known = ", ".join(sorted(FORMATS))
        raise ValueError(f"unknown keypoint format {name!r}: expected one of {known}")
    return key


def names(fmt: str) -> tuple[str, ...]:
    """Canonical joint names of a format, in the format's order."""
    return FORMATS[canonical_format(fmt)]


def num_keypoints(fmt: str) -> int:
    return len(names(fmt))


def _mirror_name(name: str) -> str:
    """Name of the mirrored joint: left_* <-> right_*, *_left <-> *_right, centre joints unchanged."""
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a) :]
    for a, b in (("_left", "_right"), ("_right", "_left")):
        if name.endswith(a):
            return name[: -len(a)] + b
    return name


def _flip_indices_of(joint_names: tuple[str, ...]) -> tuple[int, ...]:
    index = {n: i for i, n in enumerate(joint_names)}
    out = []
    for n in joint_names:
        m = _mirror_name(n)
        if m not in index:
            raise ValueError(f"keypoint {n!r} has no mirrored joint {m!r}")  # pragma: no cover - table bug
        out.append(index[m])
    return tuple(out)


FLIP_INDICES: dict[str, tuple[int, ...]] = {k: _flip_indices_of(v) for k, v in FORMATS.items()}
COCO17_FLIP: tuple[int, ...] = FLIP_INDICES["coco"]


def flip_indices(fmt: str) -> tuple[int, ...]:
    """Permutation p with ``kps_flipped = kps[..., p, :]`` after a left/right image flip.

    (The x coordinate must be mirrored separately: x' = W - x in FORMAT.md pixels.)
    """
    return FLIP_INDICES[canonical_format(fmt)]


def skeleton(fmt: str = "coco") -> tuple[tuple[int, int], ...]:
    """Limb pairs, 0-based. For COCO these are the 19 standard pairs; other formats: pairs whose
    endpoints both exist among the COCO limbs (by name) plus the format's own neck/head/hip links."""
    key = canonical_format(fmt)
    if key == "coco":
        return tuple((a - 1, b - 1) for a, b in COCO17_SKELETON)
    fmt_names = FORMATS[key]
    idx = {n: i for i, n in enumerate(fmt_names)}
    pairs = [(COCO17_NAMES[a - 1], COCO17_NAMES[b - 1]) for a, b in COCO17_SKELETON]
    pairs += [
        ("upper_neck", "head_top"),
        ("thorax", "upper_neck"),
        ("pelvis", "thorax"),
        ("neck", "nose"),
        ("neck", "left_shoulder"),
        ("neck", "right_shoulder"),
        ("neck", "mid_hip"),
        ("mid_hip", "left_hip"),
        ("mid_hip", "right_hip"),
        ("left_ankle", "left_heel"),
        ("right_ankle", "right_heel"),
        ("left_ankle", "left_big_toe"),
        ("right_ankle", "right_big_toe"),
        ("left_big_toe", "left_small_toe"),
        ("right_big_toe", "right_small_toe"),
        ("left_heel", "left_foot_index"),
        ("right_heel", "right_foot_index"),
        ("left_ankle", "left_foot_index"),
        ("right_ankle", "right_foot_index"),
        ("left_wrist", "left_pinky"),
        ("right_wrist", "right_pinky"),
        ("left_wrist", "left_index"),
        ("right_wrist", "right_index"),
        ("left_wrist", "left_thumb"),
        ("right_wrist", "right_thumb"),
    ]
    out: list[tuple[int, int]] = []
    for a, b in pairs:
        if a in idx and b in idx and (idx[a], idx[b]) not in out:
            out.append((idx[a], idx[b]))
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# Conversion
# ----------------------------------------------------------------------------------------------


def mapping(src: str, dst: str) -> np.ndarray:
    """(K_dst,) int64: index in ``src`` of each ``dst`` joint, -1 where ``src`` lacks it."""
    src_idx = {n: i for i, n in enumerate(names(src))}
    return np.array([src_idx.get(n, -1) for n in names(dst)], dtype=np.int64)


# Joints that can optionally be derived as the midpoint of two others (``convert(..., derive=True)``).
_DERIVED: dict[str, tuple[str, str]] = {
    "mid_hip": ("left_hip", "right_hip"),
    "pelvis": ("left_hip", "right_hip"),
    "neck": ("left_shoulder", "right_shoulder"),
    "thorax": ("left_shoulder", "right_shoulder"),
}

T = TypeVar("T")


def convert(kps: T, src: str, dst: str, derive: bool = False) -> tuple[T, Any]:
    """Reorder keypoints (..., K_src, C) of format ``src`` into format ``dst`` -> (..., K_dst, C).

    Joints of ``dst`` absent from ``src`` are zero rows (confidence / visibility 0). With
    ``derive=True``, ``mid_hip``/``pelvis`` (hip midpoint) and ``neck``/``thorax`` (shoulder
    midpoint) are filled when missing in ``src``: coordinates are the midpoint, the last channel
    (confidence / visibility, if C >= 3) is the minimum of the two, and the point is zero where
    either source joint has confidence 0. Returns ``(out, valid)`` with ``valid`` a (K_dst,) bool
    array (numpy for numpy input, torch for tensor input) marking joints that came from ``src``.
    Works for numpy arrays and torch tensors (differentiable w.r.t. ``kps``).
    """
    src_names = names(src)
    dst_names = names(dst)
    if kps.shape[-2] != len(src_names):  # type: ignore[attr-defined]
        raise ValueError(
            f"convert: expected {len(src_names)} {canonical_format(src)} keypoints on axis -2, "
            f"got shape {tuple(kps.shape)}"  # type: ignore[attr-defined]
        )
    idx = mapping(src, dst)
    valid = idx >= 0
    gather = np.where(valid, idx, 0)
    src_pos = {n: i for i, n in enumerate(src_names)}
    derived: list[tuple[int, int, int]] = []
    if derive:
        for j, n in enumerate(dst_names):
            if not valid[j] and n in _DERIVED:
                a, b = _DERIVED[n]
                if a in src_pos and b in src_pos:
                    derived.append((j, src_pos[a], src_pos[b]))
                    valid[j] = True

    if _is_torch(kps):
        import torch

        t = kps
        g = torch.as_tensor(gather, device=t.device)
        direct = torch.as_tensor(idx >= 0, device=t.device)
        out = t.index_select(-2, g) * direct.to(t.dtype)[:, None]
        if derived:
            out = out.clone()
            for j, a, b in derived:
                out[..., j, :] = _midpoint(t[..., a, :], t[..., b, :], torch)
        return out, torch.as_tensor(valid, device=t.device)  # type: ignore[return-value]

    arr = np.asarray(kps)
    out_np = np.take(arr, gather, axis=-2) * (idx >= 0).astype(arr.dtype)[:, None]
    for j, a, b in derived:
        out_np[..., j, :] = _midpoint(arr[..., a, :], arr[..., b, :], np)
    return out_np, valid  # type: ignore[return-value]


def _midpoint(pa: Any, pb: Any, xp: Any) -> Any:
    mid = (pa + pb) / 2
    if pa.shape[-1] >= 3:
        conf = xp.minimum(pa[..., -1:], pb[..., -1:])
        mid = xp.concatenate([mid[..., :-1], conf], -1) if xp is np else xp.cat([mid[..., :-1], conf], -1)
        mid = mid * (conf > 0)
    return mid


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def flip(kps: T, fmt: str, width: float | None = None) -> T:
    """Left/right flip keypoints (..., K, C): swap left/right joints and, if ``width`` is given,
    mirror x in FORMAT.md pixels (x' = width - x). Zero rows (missing joints) stay zero."""
    p = list(flip_indices(fmt))
    if _is_torch(kps):
        out = kps[..., p, :].clone()  # type: ignore[index]
    else:
        out = np.array(np.asarray(kps)[..., p, :], copy=True)
    if width is not None:
        present = (out != 0).any(-1) if out.shape[-1] > 0 else None
        x = width - out[..., 0]
        out[..., 0] = x * present if present is not None else x
    return out  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# Dataset joint orders used by ``everybody convert`` (appended; same conventions as above)
# ----------------------------------------------------------------------------------------------

# SPIN's 24 "ground-truth" joints (nkolot/SPIN constants.JOINT_NAMES[25:]), the order of the
# ``part`` (24, 3) and ``S`` (24, 4) arrays of SPIN's dataset npz files (H36M, MPII, LSP, COCO).
SPIN24_NAMES: tuple[str, ...] = LSP14_NAMES + (  # the first 14: LSP's order ("Neck (LSP)", "Top of Head (LSP)")
    "pelvis",  # SPIN "Pelvis (MPII)"
    "thorax",  # SPIN "Thorax (MPII)"
    "spine",  # SPIN "Spine (H36M)"
    "jaw",  # SPIN "Jaw (H36M)"
    "head",  # SPIN "Head (H36M)" (centre of the head)
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
)

# OpenPose COCO-18 order (native: Nose, Neck, RShoulder, ..., LEar): BODY_25 without MidHip and
# the feet. 3DPW's ``poses2d`` (F, 3, 18) use it.
OPENPOSE18_NAMES: tuple[str, ...] = tuple(n for n in BODY25_NAMES[:19] if n != "mid_hip")

for _key, _names in (("spin24", SPIN24_NAMES), ("openpose18", OPENPOSE18_NAMES)):
    FORMATS[_key] = _names
    FLIP_INDICES[_key] = _flip_indices_of(_names)
_ALIASES.update({"spin": "spin24", "spin-24": "spin24", "coco18": "openpose18", "openpose-18": "openpose18",
                 "3dpw": "openpose18"})  # fmt: skip
