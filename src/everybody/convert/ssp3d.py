"""SSP-3D (Sengupta et al. 2020; layout of github.com/akashsengupta1997/SSP-3D, its README and
``data/ssp3d_dataset.py``).

ROOT/labels.npz: ``fnames`` (N,) image file names; ``joints2D`` (N, 17, 3) COCO-17 (x, y,
confidence) pixels; ``shapes`` (N, 10) SMPL betas; ``poses`` (N, 72) SMPL axis-angle, global
orientation first, already in the camera frame; ``cam_trans`` (N, 3) metres; ``genders`` (N,)
'm' / 'f'; ``bbox_centres`` / ``bbox_whs`` (tight square boxes; not needed here).
ROOT/images/<fname> 512x512 RGB; ROOT/silhouettes/<fname> person silhouette.

The camera (the repo's ``config.py`` and ``utils/cam_utils.py``): vertices = SMPL(pose, betas)
+ cam_trans, projected with focal length 5000 px and the principal point at the image centre,
x right and y down, i.e. OpenCV axes: K = [[5000, 0, W/2], [0, 5000, H/2], [0, 0, 1]].

The "Everybody Is Unique" evaluation subset keeps bodies whose PVE-T from SMPL's mean shape is
>= 22.5 mm (``ConvertConfig.pvet_subset``); it needs the SMPL model(s).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from everybody.convert.common import (
    ConvertConfig,
    ConvertError,
    ConvertReport,
    ItemSpec,
    SMPLGroundTruth,
    check_array,
    coco_keypoints,
    gender_name,
    image_size,
    read_npz,
    require,
    run_items,
)

FOCAL_LENGTH = 5000.0  # SSP-3D config.FOCAL_LENGTH
KEYS = ("fnames", "joints2D", "shapes", "poses", "cam_trans", "genders")


def convert_ssp3d(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """SSP-3D at ``root`` -> FORMAT.md dataset at ``out`` (silhouette masks, K, ``smpl`` extras; gt
    and the PVE-T subset with ``config.smpl_path``)."""
    config = config or ConvertConfig()
    root = Path(root)
    report = ConvertReport("ssp3d", str(root), str(out))
    labels = config.annotations or root / "labels.npz"
    data = read_npz(labels)
    require(data, KEYS, labels)
    fnames = check_array(data["fnames"], (None,), labels, "fnames", kind="U")
    n = len(fnames)
    joints = check_array(data["joints2D"], (n, 17, 3), labels, "joints2D")
    shapes = check_array(data["shapes"], (n, None), labels, "shapes")
    if shapes.shape[1] < 10:
        raise ConvertError(str(labels), "shapes", f"expected (N, >=10) betas, got shape {shapes.shape}")
    poses = check_array(data["poses"], (n, 72), labels, "poses")
    trans = check_array(data["cam_trans"], (n, 3), labels, "cam_trans")
    genders_raw = np.asarray(data["genders"]).reshape(-1)
    if genders_raw.shape != (n,):
        raise ConvertError(
            str(labels), "genders", f"expected shape ({n},), got {np.asarray(data['genders']).shape}"
        )
    genders = [gender_name(g, labels, f"genders[{i}]") for i, g in enumerate(genders_raw)]

    gt = SMPLGroundTruth(config.smpl_path) if config.smpl_path is not None else None
    subset = config.pvet_subset
    if subset and gt is None:
        subset = False
        report.warnings.append(
            f"subset rule (PVE-T >= {config.pvet_min_mm} mm from the mean shape) skipped: it needs an SMPL "
            "model (--model-path); all items converted"
        )

    def items() -> Iterator[ItemSpec]:
        for i in range(n):
            fname = str(fnames[i])
            stem = Path(fname).with_suffix("").as_posix()
            smpl = {"pose": poses[i], "betas": shapes[i, :10], "transl": trans[i], "gender": genders[i],
                    "frame": "camera"}  # fmt: skip
            extra_ann: dict = {"keypoint_scores": [round(float(c), 4) for c in joints[i, :, 2]]}
            if subset and gt is not None:
                pvet = gt.pvet_from_mean_mm(shapes[i, :10], genders[i])
                if pvet < config.pvet_min_mm:
                    report.skip(stem, f"PVE-T from the mean shape {pvet:.1f} mm < {config.pvet_min_mm} mm")
                    continue
                extra_ann["pvet_mean_shape_mm"] = round(pvet, 3)
            image = root / "images" / fname
            K = _intrinsics(image)
            v = np.where(joints[i, :, 2] > config.min_confidence, 2.0, 0.0)
            yield ItemSpec(
                stem=stem,
                image=image,
                keypoints=coco_keypoints(joints[i, :, :2], "coco", v),
                K=K,
                mask=root / "silhouettes" / fname,
                mask_kind="silhouette",
                smpl=smpl,
                gt_smpl=smpl if gt is not None and K is not None else None,
                extras={"image": {}, "annotation": extra_ann},
            )

    return run_items(items(), Path(out), report, config, gt)


def _intrinsics(image: Path) -> np.ndarray | None:
    """SSP-3D's K for this image size (None when the image is missing: the item is skipped)."""
    if not image.is_file():
        return None
    try:
        w, h = image_size(image)
    except OSError:
        return None
    return np.array([[FOCAL_LENGTH, 0, w / 2], [0, FOCAL_LENGTH, h / 2], [0, 0, 1]], np.float64)
