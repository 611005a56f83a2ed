"""LSP and LSP-extended (Johnson & Everingham 2010/2011; layouts of their READMEs as read by HMR's
``src/datasets/lsp_to_tfrecords.py`` and SPIN's ``datasets/preprocess/lsp_dataset*.py`` and
``hr_lspet.py``).

ROOT/joints.mat, variable ``joints``, LSP-14 order (``keypoints.LSP14_NAMES``):

* LSP: (3, 14, 2000), rows x, y and a flag that is 0 for a visible and 1 for an occluded joint
  (occluded joints are labelled too) -> v = 2 / 1. Images ``images/im%04d.jpg``.
* LSP-extended: (14, 3, N), columns x, y and a flag that is 1 for a visible joint -> v = 2;
  a joint flagged 0 gets v = 1 when its point lies inside the image, else 0. Images
  ``images/im%05d.jpg`` (or, as in HR-LSPET, ``im%05d.png`` in ROOT).

The variant is told by the array's layout. With ``ConvertConfig.segmentation`` (UP-3D's
UPi-S1h folder or its ``data/lsp``), ``im%04d_part_segmentation.png`` (six parts 0..6; 255
"ignore" pixels become background) or ``im%04d_segmentation.png`` (silhouette) become the masks.
The six UP-3D labels are taken to be FORMAT.md's (1 head, 2 torso, 3/4 left/right arm, 5/6
left/right leg); check one mask against its image before relying on per-part scores.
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
    coco_keypoints,
    image_size,
    run_items,
)


def read_joints(path: Path) -> tuple[np.ndarray, str]:
    """joints.mat -> ((N, 14, 3) x, y, flag; "lsp" | "lspet")."""
    import scipy.io

    if not path.is_file():
        raise ConvertError(str(path), None, "file not found")
    try:
        mat = scipy.io.loadmat(str(path))
    except (OSError, ValueError, TypeError, NotImplementedError) as e:
        raise ConvertError(str(path), None, f"cannot read the .mat file ({type(e).__name__}: {e})") from None
    if "joints" not in mat:
        raise ConvertError(str(path), "joints", "missing key")
    j = np.asarray(mat["joints"])
    if j.dtype.kind not in "fiu" or j.ndim != 3:
        raise ConvertError(str(path), "joints", f"expected a numeric 3-d array, got {j.dtype} {j.shape}")
    if j.shape[:2] == (3, 14):
        return j.astype(np.float64).transpose(2, 1, 0), "lsp"
    if j.shape[:2] == (14, 3):
        return j.astype(np.float64).transpose(2, 0, 1), "lspet"
    raise ConvertError(
        str(path), "joints", f"expected (3, 14, N) (LSP) or (14, 3, N) (LSP-extended), got {j.shape}"
    )


def _image_path(root: Path, i: int, variant: str) -> Path:
    names = (f"im{i + 1:04d}.jpg",) if variant == "lsp" else (f"im{i + 1:05d}.jpg", f"im{i + 1:05d}.png")
    for folder in (root / "images", root):
        for name in names:
            if (folder / name).is_file():
                return folder / name
    return root / "images" / names[0]


def _segmentation(folder: Path, base: str, kind: str) -> tuple[Path, str]:
    for d in (folder, folder / "data" / "lsp", folder / "lsp"):
        if kind == "parts" and (d / f"{base}_part_segmentation.png").is_file():
            return d / f"{base}_part_segmentation.png", "parts"
        if (d / f"{base}_segmentation.png").is_file():
            return d / f"{base}_segmentation.png", "silhouette"
    return folder / f"{base}_{'part_' if kind == 'parts' else ''}segmentation.png", kind


def convert_lsp(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """LSP / LSP-extended at ``root`` -> FORMAT.md dataset (keypoints; masks with ``config.segmentation``)."""
    config = config or ConvertConfig()
    root = Path(root)
    path = config.annotations or root / "joints.mat"
    joints, variant = read_joints(path)
    report = ConvertReport("lsp" if variant == "lsp" else "lspet", str(root), str(out))
    seg = config.segmentation
    if seg is not None and variant != "lsp":
        report.warnings.append(
            "--segmentation ignored: UP-3D's LSP segmentations cover LSP, not LSP-extended"
        )
        seg = None

    def items() -> Iterator[ItemSpec]:
        for i in range(joints.shape[0]):
            image = _image_path(root, i, variant)
            stem = image.stem
            pts = joints[i]
            if variant == "lsp":
                v = np.where(pts[:, 2] == 0, 2.0, 1.0)
            else:
                v = np.where(pts[:, 2] > 0, 2.0, 1.0)
                if image.is_file():
                    w, h = image_size(image)
                    inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
                    v = np.where((pts[:, 2] > 0) | inside, v, 0.0)
            mask, kind = (None, "silhouette")
            if seg is not None:
                mask, kind = _segmentation(seg, stem, config.segmentation_kind)
            yield ItemSpec(stem=stem, image=image, keypoints=coco_keypoints(pts[:, :2], "lsp", v),
                           mask=mask, mask_kind=kind)  # fmt: skip

    return run_items(items(), Path(out), report, config, None)
