"""What every dataset reader shares: options, the report, key checks, image linking, SMPL ground truth.

A reader turns one dataset's own layout into a FORMAT.md dataset through ``DatasetWriter``
(atomic, resumable writes). Conventions of every reader:

* keypoints are COCO-17 rows (x, y, v) in the dataset's own pixel coordinates (no half-pixel
  shift is applied); joints are reordered with ``everybody.body.keypoints.convert``;
* v = 2 for a labelled joint the dataset marks visible (or whose confidence is above
  ``ConvertConfig.min_confidence``), 1 for a labelled but occluded joint, 0 otherwise;
* a broken input file or a missing / mis-shaped key raises ``ConvertError`` (a ``DataError``:
  one line ``<file>: <key>: <problem>``); a broken item (missing image...) is recorded in the
  report and skipped (or written without the missing extra, e.g. a silhouette) and the
  conversion goes on;
* SMPL parameters are kept per annotation under the ``smpl`` key (README: extensions of the
  on-disk format); with an SMPL model (``ConvertConfig.smpl_path``) a FORMAT.md ``gt/<stem>.npz``
  is written as well, with vertices and joints in the camera frame (OpenCV axes, metres).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from everybody.body import keypoints as kp
from everybody.body.smpl import load_smpl
from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.writer import DatasetWriter
from everybody.io_utils import atomic_write_json
from everybody.safe_pickle import safe_load_npz

__all__ = [
    "ConvertConfig",
    "ConvertError",
    "ConvertReport",
    "ItemSpec",
    "SMPLGroundTruth",
    "REPORT_FILE",
    "check_array",
    "coco_keypoints",
    "read_npz",
    "require",
    "round_list",
    "run_items",
    "spin_box",
]

REPORT_FILE = "convert.json"
FLUSH_EVERY = 200  # items between two annotations.json rewrites (resume granularity)


class ConvertError(DataError):
    """A dataset file is missing, unreadable, or lacks a key / has a key of the wrong shape."""


@dataclass
class ConvertConfig:
    """Options of ``everybody convert`` (dataset-specific ones are ignored by other readers).

    link: "copy" (bytes through the writer) or "hardlink" (``os.link``, copy across devices).
    min_confidence: keypoints with a detector confidence <= this get v = 0 (SSP-3D, 3DPW).
    limit: convert at most this many items (None: all), in the dataset's order.
    smpl_path: SMPL model file or folder (``SMPL_{NEUTRAL,MALE,FEMALE}.pkl``); with a folder the
    dataset's genders pick the model, with a file it is used for every item.
    annotations: the annotation file when it is not at the reader's default place.
    split: 3DPW ``train|validation|test|all``; COCO the image folder (default from the file name).
    frame_stride: 3DPW keeps every n-th frame.
    pvet_subset: SSP-3D: keep only bodies whose PVE-T from the mean shape is >= ``pvet_min_mm``.
    segmentation: LSP: folder of the UP-3D/UPi-S1h LSP segmentations (``data/lsp/im0001_*.png``).
    segmentation_kind: LSP "parts" (``*_part_segmentation.png``, 0..6) or "silhouette".
    min_keypoints: COCO: minimum number of labelled keypoints of a person (SPIN keeps people with
    all 12 limb joints: ``coco_limbs_required``).
    spin_box_factor: SPIN npz: box side = 200 * scale / factor (SPIN enlarged tight boxes by 1.2;
    0.9 for Human3.6M).
    """

    link: str = "copy"
    min_confidence: float = 0.0
    limit: int | None = None
    smpl_path: Path | None = None
    annotations: Path | None = None
    split: str | None = None
    frame_stride: int = 1
    pvet_subset: bool = False
    pvet_min_mm: float = 22.5
    segmentation: Path | None = None
    segmentation_kind: str = "parts"
    min_keypoints: int = 1
    coco_limbs_required: bool = True
    spin_box_factor: float | None = None

    def __post_init__(self) -> None:
        if self.link not in ("copy", "hardlink"):
            raise ValueError(f"link: expected 'copy' or 'hardlink', got {self.link!r}")
        if self.segmentation_kind not in ("parts", "silhouette"):
            raise ValueError(
                f"segmentation_kind: expected 'parts' or 'silhouette', got {self.segmentation_kind!r}"
            )
        if self.frame_stride < 1:
            raise ValueError(f"frame_stride: expected >= 1, got {self.frame_stride}")
        if self.limit is not None and self.limit < 0:
            raise ValueError(f"limit: expected >= 0, got {self.limit}")
        if self.spin_box_factor is not None and not self.spin_box_factor > 0:
            raise ValueError(f"spin_box_factor: expected > 0, got {self.spin_box_factor}")
        for name in ("smpl_path", "annotations", "segmentation"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, Path(v).expanduser())


@dataclass
class ConvertReport:
    """What a conversion did; written to ``DATASET/convert.json``.

    ``written``: items added by this run; ``kept``: items already in the dataset (resume);
    ``skipped``: ``[{"item", "reason"}]`` items left out (missing image, subset rule...);
    ``warnings``: per-item problems that did not drop the item, and dataset-wide notes.
    """

    dataset: str
    root: str
    out: str
    written: int = 0
    kept: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    gt: str = "none"
    settings: dict[str, Any] = field(default_factory=dict)

    def skip(self, item: str, reason: str) -> None:
        self.skipped.append({"item": item, "reason": reason})

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ItemSpec:
    """One person of the source dataset, ready for ``DatasetWriter.add``.

    keypoints (17, 3) COCO-17 (x, y, v) pixels; bbox (x, y, w, h) or None (tight box of the
    labelled keypoints); K (3, 3) or None; image: source image path; mask: uint8 (H, W) labels or
    bool silhouette, or a path to a PNG read lazily (``mask_kind`` says which); smpl: the body
    parameters as the dataset gives them (the ``smpl`` annotation extra); gt_smpl: the same body
    in the camera frame for ``SMPLGroundTruth.arrays`` (None: no gt npz for this item).
    """

    stem: str
    image: Path
    keypoints: np.ndarray
    bbox: np.ndarray | None = None
    K: np.ndarray | None = None
    mask: np.ndarray | Path | None = None
    mask_kind: str = "silhouette"
    smpl: dict[str, Any] | None = None
    gt_smpl: dict[str, Any] | None = None
    extras: dict[str, dict[str, Any]] = field(default_factory=lambda: {"image": {}, "annotation": {}})


# ----------------------------------------------------------------------------------------------
# Reading inputs
# ----------------------------------------------------------------------------------------------


def read_npz(path: Path) -> dict[str, Any]:
    """The arrays of an input ``.npz``; object arrays go through the allow-list unpickler."""
    if not path.is_file():
        raise DataFileNotFound(str(path), None, "file not found")
    try:
        return safe_load_npz(path)
    except Exception as e:  # zipfile.BadZipFile, truncated data, foreign pickles
        raise ConvertError(str(path), None, f"cannot read npz ({type(e).__name__}: {e})") from None


def require(data: Mapping[str, Any], keys: Iterable[str], file: Path | str) -> None:
    """ConvertError naming ``file`` and the first missing key."""
    for key in keys:
        if key not in data:
            raise ConvertError(str(file), key, "missing key")


def check_array(
    value: Any, shape: Sequence[int | None], file: Path | str, key: str, kind: str = "f"
) -> np.ndarray:
    """``value`` as an array of ``shape`` (None = any length); kind "f" numbers (float64) or "U" text."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ConvertError(str(file), key, f"not an array ({e})") from None
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        raise ConvertError(str(file), key, f"expected shape {want}, got {tuple(arr.shape)}")
    if kind == "U":
        if arr.dtype.kind == "S":
            return np.char.decode(arr, "utf-8")
        if arr.dtype.kind == "O":
            if not all(isinstance(x, (str, bytes)) for x in arr.reshape(-1)):
                raise ConvertError(str(file), key, "expected strings")
            return np.array(
                [x.decode("utf-8") if isinstance(x, bytes) else x for x in arr.reshape(-1)]
            ).reshape(arr.shape)
        if arr.dtype.kind != "U":
            raise ConvertError(str(file), key, f"expected strings, got dtype {arr.dtype}")
        return arr
    if arr.dtype.kind not in "fiub":
        raise ConvertError(str(file), key, f"expected numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def coco_keypoints(points: np.ndarray, fmt: str, v: np.ndarray) -> np.ndarray:
    """(K, >=2) points of keypoint format ``fmt`` and their (K,) v in {0, 1, 2} -> (17, 3) COCO-17;
    joints COCO has and ``fmt`` lacks get v = 0; non-finite points get v = 0."""
    xyv = np.concatenate([np.asarray(points, np.float64)[:, :2], np.asarray(v, np.float64)[:, None]], 1)
    bad = ~np.isfinite(xyv).all(1)
    xyv[bad] = 0.0
    out, _valid = kp.convert(xyv, fmt, "coco")
    out = np.asarray(out, np.float64)
    out[out[:, 2] == 0] = 0.0
    return out


def spin_box(center: np.ndarray, scale: float, factor: float) -> np.ndarray:
    """SPIN's (center (2,), scale = box side / 200) -> square (x, y, w, h), side 200 * scale / factor."""
    side = 200.0 * float(scale) / factor
    return np.array([center[0] - side / 2, center[1] - side / 2, side, side], np.float64)


def round_list(x: Any, decimals: int = 6) -> list[Any]:
    """Nested lists of rounded floats (JSON extras)."""
    arr = np.round(np.asarray(x, np.float64), decimals)
    arr[arr == 0] = 0.0
    return arr.tolist()


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header (no decode)."""
    with Image.open(path) as img:
        return int(img.size[0]), int(img.size[1])


def _link_into(src: Path, dst: Path) -> None:
    """Hard-link ``src`` at ``dst`` atomically (temporary link + rename); copy across devices."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    os.close(fd)
    os.unlink(tmp)
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_mask(spec: ItemSpec, width: int, height: int) -> np.ndarray:
    m = spec.mask
    if isinstance(m, Path):
        with Image.open(m) as img:
            arr = np.asarray(img.convert("L") if img.mode not in ("L", "P") else img)
    else:
        arr = np.asarray(m)
    if arr.shape[:2] != (height, width):
        raise ValueError(f"mask is {arr.shape[1]}x{arr.shape[0]} but the image is {width}x{height}")
    if spec.mask_kind == "silhouette":
        return arr > 0
    arr = arr.astype(np.int64)
    ignored = arr == 255  # UP-3D's "ignore" label: not a part, written as background
    arr[ignored] = 0
    if arr.min() < 0 or arr.max() > 6:
        raise ValueError(
            f"part labels {sorted(set(np.unique(arr).tolist()) - set(range(7)))[:6]} outside 0..6"
        )
    return arr.astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# SMPL ground truth
# ----------------------------------------------------------------------------------------------


class SMPLGroundTruth:
    """FORMAT.md gt from SMPL parameters, with the user's SMPL model(s).

    ``arrays(smpl, K)``: smpl = {"pose": (72,) axis-angle, global orientation first, "betas":
    (10,), "transl": (3,) metres, "gender": "male" | "female" | "neutral"}, all in the camera
    frame (OpenCV axes). Returns ``write_gt`` keyword arguments: vertices / joints3d (COCO-17 from
    the model's documented regressor) in the camera frame, rest_vertices (zero pose, model frame).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.per_gender = self.path.is_dir()
        self._models: dict[str, Any] = {}

    def model(self, gender: str) -> Any:
        key = gender if self.per_gender else "neutral"
        if key not in self._models:
            self._models[key] = load_smpl(self.path, gender=key)
        return self._models[key]

    def camera_transl(
        self, betas: np.ndarray, gender: str, rot: np.ndarray, t: np.ndarray, transl_world: np.ndarray
    ) -> np.ndarray:
        """Translation that puts SMPL(pose with root R @ R_root, betas) where R @ SMPL_world + t is.

        SMPL rotates about its rest pelvis j0, so transl_cam = R (j0 + transl_world) + t - j0."""
        m = self.model(gender)
        with torch.no_grad():
            shape = torch.as_tensor(np.asarray(betas, np.float64)[None, :10], dtype=m.v_template.dtype)
            j0 = (m.J_regressor @ m.shaped(shape))[0, 0].double().numpy()
        return rot @ (j0 + transl_world) + t - j0

    def arrays(self, smpl: Mapping[str, Any], K: np.ndarray) -> dict[str, Any]:
        m = self.model(str(smpl["gender"]))
        dt = m.v_template.dtype
        pose = torch.as_tensor(np.asarray(smpl["pose"], np.float64).reshape(1, 24, 3), dtype=dt)
        shape = torch.as_tensor(np.asarray(smpl["betas"], np.float64).reshape(1, -1)[:, :10], dtype=dt)
        transl = torch.as_tensor(np.asarray(smpl["transl"], np.float64).reshape(1, 3), dtype=dt)
        with torch.no_grad():
            out = m(pose, shape, transl)
        params = m.params_to_json(pose[0], shape[0], transl[0])
        params["gender"] = str(smpl["gender"])
        params["frame"] = "camera"
        return {
            "joints3d": out.joints[0].numpy(),
            "vertices": out.vertices[0].numpy(),
            "rest_vertices": out.rest_vertices[0].numpy(),
            "body_model": m.id,
            "params": params,
            "K": np.asarray(K, np.float64),
        }

    def pvet_from_mean_mm(self, betas: np.ndarray, gender: str) -> float:
        """PVE-T (FORMAT.md: centroid-centred rest meshes) of ``betas`` against the mean shape, mm."""
        m = self.model(gender)
        dt = m.v_template.dtype
        with torch.no_grad():
            b = torch.as_tensor(np.asarray(betas, np.float64).reshape(1, -1)[:, :10], dtype=dt)
            rest = m.shaped(torch.cat([b, torch.zeros_like(b)]))
            rest = rest - rest.mean(1, keepdim=True)
            return float((rest[0] - rest[1]).norm(dim=-1).mean()) * 1000.0


GENDERS = {
    "m": "male",
    "f": "female",
    "n": "neutral",
    "male": "male",
    "female": "female",
    "neutral": "neutral",
}


def gender_name(raw: Any, file: Path | str, key: str) -> str:
    """'m' / 'f' / 'male' / ... -> "male" | "female" | "neutral" (ConvertError otherwise)."""
    text = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
    g = GENDERS.get(text.strip().lower())
    if g is None:
        raise ConvertError(str(file), key, f"unknown gender {text!r} (expected 'm' or 'f')")
    return g


# ----------------------------------------------------------------------------------------------
# The write loop
# ----------------------------------------------------------------------------------------------


def run_items(
    items: Iterable[ItemSpec],
    out: Path,
    report: ConvertReport,
    config: ConvertConfig,
    gt: SMPLGroundTruth | None = None,
) -> ConvertReport:
    """Write ``items`` into the dataset at ``out`` (resuming: stems already there are kept), flush
    every ``FLUSH_EVERY`` items, and write the report to ``out/convert.json``."""
    report.gt = "smpl" if gt is not None else "none"
    if config.smpl_path is not None and gt is None:
        report.warnings.append(
            f"--model-path not used: {report.dataset} gives no camera-frame SMPL bodies (translation and "
            "intrinsics), so no gt/ is written"
        )
    report.settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}
    with DatasetWriter(out) as writer:
        done = writer.done_stems()
        seen: set[str] = set()
        pending = 0
        for spec in items:
            if config.limit is not None and report.written + report.kept >= config.limit:
                break
            if spec.stem in seen:
                report.skip(spec.stem, "duplicate stem in the source dataset (first one kept)")
                continue
            seen.add(spec.stem)
            if spec.stem in done:
                report.kept += 1
                continue
            if _write_one(writer, spec, report, config, gt):
                report.written += 1
                pending += 1
            if pending >= FLUSH_EVERY:
                writer.flush()
                pending = 0
    atomic_write_json(Path(out) / REPORT_FILE, report.to_json(), indent=1)
    return report


def _write_one(
    writer: DatasetWriter,
    spec: ItemSpec,
    report: ConvertReport,
    config: ConvertConfig,
    gt: SMPLGroundTruth | None,
) -> bool:
    if not spec.image.is_file():
        report.skip(spec.stem, f"image {spec.image} not found")
        return False
    try:
        width, height = image_size(spec.image)
    except OSError as e:
        report.skip(spec.stem, f"image {spec.image} unreadable: {e}")
        return False
    suffix = spec.image.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        report.skip(spec.stem, f"image {spec.image}: only PNG and JPEG are supported")
        return False
    file_name = spec.stem + suffix
    mask = None
    if spec.mask is not None:
        if isinstance(spec.mask, Path) and not spec.mask.is_file():
            report.warnings.append(f"{spec.stem}: mask {spec.mask} not found (item written without a mask)")
        else:
            try:
                mask = _read_mask(spec, width, height)
            except (OSError, ValueError) as e:
                report.warnings.append(f"{spec.stem}: mask {spec.mask}: {e} (item written without a mask)")
    extras = {
        "image": dict(spec.extras.get("image", {})),
        "annotation": dict(spec.extras.get("annotation", {})),
    }
    extras["image"]["source"] = str(spec.image)
    if spec.smpl is not None:
        extras["annotation"]["smpl"] = {
            k: (round_list(v) if isinstance(v, (np.ndarray, list, tuple)) else v)
            for k, v in spec.smpl.items()
        }
    gt_args = None
    if gt is not None and spec.gt_smpl is not None and spec.K is not None:
        try:
            gt_args = gt.arrays(spec.gt_smpl, spec.K)
        except (OSError, ValueError) as e:
            raise ConvertError(str(gt.path), None, f"cannot use the SMPL model: {e}") from None
    image_bytes = None
    linked = Path(writer.root) / "images" / file_name
    if config.link == "copy":
        image_bytes = spec.image.read_bytes()
    else:
        _link_into(spec.image, linked)
    try:
        writer.add(
            spec.stem, spec.keypoints, spec.bbox, width, height, K=spec.K, image=image_bytes, mask=mask,
            gt=gt_args, file_name=file_name, extras=extras,
        )  # fmt: skip
    except DataError as e:
        if config.link == "hardlink":
            linked.unlink(missing_ok=True)
        report.skip(spec.stem, str(e))
        return False
    return True
