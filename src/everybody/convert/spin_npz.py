"""SPIN's dataset npz files (nkolot/SPIN ``datasets/preprocess/*.py``): Human3.6M and MPII.

One row per person: ``imgname`` (N,) image path relative to the dataset folder (e.g.
``images/S9_Directions_1.54138969_000001.jpg``); ``center`` (N, 2) box centre, pixels;
``scale`` (N,) box side / 200 (SPIN enlarges tight boxes by 1.2; by 0.9 the Human3.6M mask boxes);
``part`` (N, 24, 3) 2D keypoints (x, y, 1 = labelled) in SPIN's 24-joint order
(``keypoints.SPIN24_NAMES``); optional ``S`` (N, 24, 4) 3D joints (x, y, z metres, camera frame,
root-centred; 1 = labelled), ``pose`` (N, 72) and ``shape`` (N, 10) SMPL (MoSh) parameters.
SPIN's Human3.6M validation files (``h36m_valid_protocol{1,2}.npz``) have no ``part``: their items
are written with unlabelled keypoints (all v = 0) and a warning.

Stems are the image stems; a second person of the same image gets ``_p1``, a third ``_p2``...
Extras per annotation: ``keypoints3d`` (17 rows [x, y, z, v], COCO-17, from ``S``),
``keypoints3d_spin24`` (``S`` itself, 24 rows in SPIN's order, for SPIN's 14-joint protocol) and ``smpl``
({"pose", "betas", "frame": "as_stored"}: no translation, the npz gives none). There are no
intrinsics in these files, so no K and no gt npz (FORMAT.md's gt needs camera-frame meshes).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from everybody.body import keypoints as kp
from everybody.convert.common import (
    ConvertConfig,
    ConvertError,
    ConvertReport,
    ItemSpec,
    check_array,
    coco_keypoints,
    read_npz,
    require,
    round_list,
    run_items,
    spin_box,
)

REQUIRED = ("imgname", "center", "scale")
DEFAULT_BOX_FACTOR = {"h36m": 0.9, "mpii": 1.2, "spin": 1.2}


def find_annotations(root: Path, config: ConvertConfig, dataset: str) -> Path:
    """``config.annotations``, else the only ``*.npz`` in ``root`` (ConvertError otherwise)."""
    if config.annotations is not None:
        return config.annotations
    found = sorted(root.glob("*.npz"))
    if len(found) != 1:
        what = "no .npz" if not found else f"{len(found)} .npz files"
        raise ConvertError(str(root), None, f"{what} found: pass the SPIN {dataset} npz with --annotations")
    return found[0]


def convert_spin_npz(
    root: Path, out: Path, config: ConvertConfig | None = None, dataset: str = "spin"
) -> ConvertReport:
    """A SPIN-layout npz (images under ``root``) -> FORMAT.md dataset at ``out``."""
    config = config or ConvertConfig()
    root = Path(root)
    report = ConvertReport(dataset, str(root), str(out))
    path = find_annotations(root, config, dataset)
    data = read_npz(path)
    require(data, REQUIRED, path)
    names = check_array(data["imgname"], (None,), path, "imgname", kind="U")
    n = len(names)
    center = check_array(data["center"], (n, 2), path, "center")
    scale = check_array(np.asarray(data["scale"]).reshape(-1), (n,), path, "scale")
    part = check_array(data["part"], (n, 24, 3), path, "part") if "part" in data else None
    S = check_array(data["S"], (n, 24, 4), path, "S") if "S" in data else None
    pose = check_array(data["pose"], (n, 72), path, "pose") if "pose" in data else None
    shape = check_array(data["shape"], (n, None), path, "shape") if "shape" in data else None
    if (pose is None) != (shape is None):
        raise ConvertError(
            str(path), "shape" if shape is None else "pose", "missing key (pose and shape go together)"
        )
    if part is None:
        report.warnings.append(
            f"{path}: no 'part' key: items have unlabelled keypoints (v = 0) and the center/scale box"
        )
    factor = config.spin_box_factor or DEFAULT_BOX_FACTOR.get(dataset, 1.2)

    def items() -> Iterator[ItemSpec]:
        seen: dict[str, int] = {}
        for i in range(n):
            rel = str(names[i])
            base = Path(rel).with_suffix("").name
            k = seen.get(base, 0)
            seen[base] = k + 1
            stem = base if k == 0 else f"{base}_p{k}"
            if part is not None:
                keypoints = coco_keypoints(part[i, :, :2], "spin24", np.where(part[i, :, 2] > 0, 2.0, 0.0))
            else:
                keypoints = np.zeros((17, 3))
            ann: dict = {}
            if S is not None:
                s17, _ = kp.convert(S[i], "spin24", "coco")
                s17 = np.asarray(s17)
                s17[:, 3] = (s17[:, 3] > 0).astype(np.float64)
                s17[s17[:, 3] == 0] = 0.0
                ann["keypoints3d"] = round_list(s17)
                ann["keypoints3d_spin24"] = round_list(S[i])  # SPIN's 14-joint H36M protocol needs neck/head
            smpl = None
            if pose is not None and shape is not None:
                smpl = {"pose": pose[i], "betas": shape[i, :10], "frame": "as_stored"}
            yield ItemSpec(
                stem=stem,
                image=root / rel,
                keypoints=keypoints,
                bbox=spin_box(center[i], scale[i], factor),
                smpl=smpl,
                extras={"image": {"imgname": rel}, "annotation": ann},
            )

    return run_items(items(), Path(out), report, config, None)


def convert_h36m(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """Human3.6M in SPIN's npz layout (``h36m_valid_protocol{1,2}.npz``, ``h36m_train.npz``)."""
    return convert_spin_npz(root, out, config, dataset="h36m")


def convert_mpii(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """MPII in SPIN's npz layout (``mpii_train.npz``). The official ``mpii_human_pose_v1_u12_1.mat``
    is not read: convert it with SPIN's preprocessing first."""
    config = config or ConvertConfig()
    if config.annotations is not None and config.annotations.suffix.lower() == ".mat":
        raise ConvertError(
            str(config.annotations), None,
            "the official MPII .mat annotations are not supported: use SPIN's mpii_train.npz",
        )  # fmt: skip
    return convert_spin_npz(root, out, config, dataset="mpii")
