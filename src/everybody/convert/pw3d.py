"""3DPW (von Marcard et al. 2018; layout of its README and of SPIN's ``datasets/preprocess/pw3d.py``).

ROOT/sequenceFiles/{train,validation,test}/<sequence>.pkl: Python-2 pickles (read with the
project's allow-list ``everybody.safe_pickle.SafeUnpickler``, encoding latin1), one dict per sequence of F frames and
P people: ``sequence`` str; ``genders`` P x 'm'/'f'; ``poses`` P x (F, 72) SMPL axis-angle in
the world frame; ``betas`` P x (>=10,); ``trans`` P x (F, 3) metres, world; ``cam_poses``
(F, 4, 4) world -> camera extrinsics; ``cam_intrinsics`` (3, 3); ``poses2d`` P x (F, 3, 18)
OpenPose COCO-18 (x, y, confidence) pixels; ``campose_valid`` P x (F,) whether the frame's
camera pose (and so the person's ground truth) is valid. ``jointPositions`` and
``img_frame_ids`` are not needed. ROOT/imageFiles/<sequence>/image_%05d.jpg is frame f.

One item per person and valid frame, stem ``<sequence>_<frame:05d>_p<person>``. The camera is
OpenCV-like (x right, y down, z forward), so ``cam_intrinsics`` is the FORMAT.md K. The
``smpl`` extra keeps the world-frame parameters with ``cam_pose``; the gt npz (with an SMPL model)
is in the camera frame: root R_cam R_root and transl = R_cam (j0 + trans) + t_cam - j0, j0 the rest
pelvis (SMPL rotates about it), so SMPL(pose_cam, betas, transl) = R_cam SMPL_world + t_cam.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from everybody.body import keypoints as kp
from everybody.convert.common import (
    ConvertConfig,
    ConvertError,
    ConvertReport,
    ItemSpec,
    SMPLGroundTruth,
    check_array,
    coco_keypoints,
    gender_name,
    require,
    run_items,
)
from everybody.safe_pickle import SafeUnpickler

SPLITS = ("train", "validation", "test")
KEYS = (
    "sequence",
    "genders",
    "poses",
    "betas",
    "trans",
    "cam_poses",
    "cam_intrinsics",
    "poses2d",
    "campose_valid",
)


def read_sequence(path: Path) -> dict[str, Any]:
    """One 3DPW sequence pickle through ``SafeUnpickler`` (no code runs; unknown classes are stubs)."""
    try:
        with open(path, "rb") as fh:
            data = SafeUnpickler(fh, encoding="latin1").load()
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, AttributeError, ImportError, KeyError,
            TypeError, IndexError) as e:  # fmt: skip
        raise ConvertError(
            str(path), None, f"cannot read the sequence pickle ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(data, dict):
        raise ConvertError(str(path), None, f"expected a dict, got {type(data).__name__}")
    require(data, KEYS, path)
    return data


def _per_person(data: dict[str, Any], key: str, path: Path, people: int) -> list[Any]:
    val = data[key]
    if isinstance(val, np.ndarray) and val.dtype != object:
        val = list(val)
    if not isinstance(val, (list, tuple, np.ndarray)) or len(val) != people:
        raise ConvertError(
            str(path), key, f"expected one entry per person ({people}), got {type(val).__name__}"
        )
    return list(val)


def sequence_files(root: Path, split: str | None) -> list[Path]:
    """The sequence pickles of a split ("test" by default, or "all")."""
    split = split or "test"
    names = SPLITS if split == "all" else (split,)
    if any(s not in SPLITS for s in names):
        raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)} or 'all'")
    files: list[Path] = []
    for s in names:
        d = root / "sequenceFiles" / s
        if not d.is_dir():
            raise ConvertError(str(d), None, "folder of sequence pickles not found")
        files += sorted(d.glob("*.pkl"))
    return files


def convert_3dpw(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """3DPW at ``root`` (split ``config.split``) -> FORMAT.md dataset at ``out`` (K, keypoints from
    ``poses2d``, ``smpl`` extras; gt with ``config.smpl_path``)."""
    from scipy.spatial.transform import Rotation

    config = config or ConvertConfig()
    root = Path(root)
    report = ConvertReport("3dpw", str(root), str(out))
    gt = SMPLGroundTruth(config.smpl_path) if config.smpl_path is not None else None
    files = sequence_files(root, config.split)
    if not files:
        report.warnings.append(f"no sequence pickles under {root / 'sequenceFiles'}")

    def items() -> Iterator[ItemSpec]:
        for path in files:
            data = read_sequence(path)
            seq = data["sequence"]
            if isinstance(seq, bytes):
                seq = seq.decode("utf-8")
            if not isinstance(seq, str) or not seq or "/" in seq:
                raise ConvertError(
                    str(path), "sequence", f"expected a string (the sequence name), got {type(seq).__name__}"
                )
            people = len(data["poses"]) if isinstance(data["poses"], (list, tuple, np.ndarray)) else -1
            if people < 1:
                raise ConvertError(str(path), "poses", "expected a list with one (F, 72) array per person")
            poses = _per_person(data, "poses", path, people)
            frames = check_array(poses[0], (None, 72), path, "poses[0]").shape[0]
            cam_poses = check_array(data["cam_poses"], (frames, 4, 4), path, "cam_poses")
            K = check_array(data["cam_intrinsics"], (3, 3), path, "cam_intrinsics")
            betas = _per_person(data, "betas", path, people)
            trans = _per_person(data, "trans", path, people)
            poses2d = _per_person(data, "poses2d", path, people)
            valid = _per_person(data, "campose_valid", path, people)
            genders = _per_person(data, "genders", path, people)
            for p in range(people):
                pose_p = check_array(poses[p], (frames, 72), path, f"poses[{p}]")
                beta_p = check_array(betas[p], (None,), path, f"betas[{p}]")
                if beta_p.shape[0] < 10:
                    raise ConvertError(
                        str(path), f"betas[{p}]", f"expected >= 10 betas, got {beta_p.shape[0]}"
                    )
                trans_p = check_array(trans[p], (frames, 3), path, f"trans[{p}]")
                kp_p = check_array(poses2d[p], (frames, 3, 18), path, f"poses2d[{p}]")
                valid_p = check_array(valid[p], (frames,), path, f"campose_valid[{p}]").astype(bool)
                gender = gender_name(genders[p], path, f"genders[{p}]")
                for f in range(0, frames, config.frame_stride):
                    stem = f"{seq}_{f:05d}_p{p}"
                    if not valid_p[f]:
                        report.skip(stem, "campose_valid is 0")
                        continue
                    pts = kp_p[f].T  # (18, 3) x, y, confidence
                    v = np.where(pts[:, 2] > config.min_confidence, 2.0, 0.0)
                    coco = coco_keypoints(pts[:, :2], "openpose18", v)
                    scores = _scores(pts[:, 2])
                    smpl = {"pose": pose_p[f], "betas": beta_p[:10], "transl": trans_p[f], "gender": gender,
                            "frame": "world", "cam_pose": cam_poses[f]}  # fmt: skip
                    gt_smpl = None
                    if gt is not None:
                        rot, t = cam_poses[f, :3, :3], cam_poses[f, :3, 3]
                        pose_cam = pose_p[f].copy()
                        pose_cam[:3] = (
                            Rotation.from_matrix(rot) * Rotation.from_rotvec(pose_p[f, :3])
                        ).as_rotvec()
                        transl = gt.camera_transl(beta_p, gender, rot, t, trans_p[f])
                        gt_smpl = {"pose": pose_cam, "betas": beta_p[:10], "transl": transl, "gender": gender}
                    yield ItemSpec(
                        stem=stem,
                        image=root / "imageFiles" / seq / f"image_{f:05d}.jpg",
                        keypoints=coco,
                        K=K,
                        smpl=smpl,
                        gt_smpl=gt_smpl,
                        extras={
                            "image": {"sequence": seq, "frame": f},
                            "annotation": {"keypoint_scores": scores, "person": p},
                        },  # fmt: skip
                    )

    return run_items(items(), Path(out), report, config, gt)


def _scores(conf: np.ndarray) -> list[float]:
    """OpenPose-18 confidences -> COCO-17 ``keypoint_scores`` (0 where COCO has no such joint)."""
    out, _valid = kp.convert(np.asarray(conf, np.float64)[:, None], "openpose18", "coco")
    return [round(float(c), 4) for c in np.asarray(out)[:, 0]]
