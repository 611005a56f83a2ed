"""Dataset directories (FORMAT.md): reading, validation, a torch Dataset, batched iteration and writing.

Layout::

    DATASET/annotations.json     COCO person keypoints, one annotation per image (required)
    DATASET/images/<file_name>   RGB image (optional)
    DATASET/masks/<stem>.png     part labels 0..6 or silhouette 0/255, image size (optional)
    DATASET/gt/<stem>.npz        ground truth, schema of ``write_gt`` (optional)

Pixels: origin at the top-left corner of the top-left pixel (FORMAT.md). Keypoints are (17, 3)
float32 rows (x, y, v) in COCO-17 order, v in {0, 1, 2}. Every problem raises ``DataError``
with a one-line message naming the file and the field.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.utils.data

from everybody.body.keypoints import COCO17_NAMES, COCO17_SKELETON
from everybody.data.errors import DataError, DataFileNotFound
from everybody.io_utils import (
    atomic_write_bytes,
    atomic_write_json,
    json_dumps,
    save_npz_atomic,
    save_png_atomic,
)

__all__ = [
    "Item",
    "Dataset",
    "TorchDataset",
    "iter_batches",
    "DatasetWriter",
    "write_gt",
    "read_gt",
    "gt_arrays",
    "check_mask",
    "coco_category",
    "KEYPOINT_DECIMALS",
    "MaskKind",
]

ANNOTATIONS = "annotations.json"
IMAGES_DIR = "images"
MASKS_DIR = "masks"
GT_DIR = "gt"
NUM_KEYPOINTS = len(COCO17_NAMES)
KEYPOINT_DECIMALS = 3  # pixels are written rounded to 1/1000 so annotations.json is byte-deterministic
K_DECIMALS = 6
MAX_LABEL = 6
SILHOUETTE = 255

MaskKind = Literal["parts", "silhouette"]
MaskMode = Literal["labels", "onehot", "none"]


def coco_category() -> dict[str, Any]:
    """The single COCO category of every dataset: person, COCO-17 names, 1-based skeleton."""
    return {
        "id": 1,
        "name": "person",
        "supercategory": "person",
        "keypoints": list(COCO17_NAMES),
        "skeleton": [list(p) for p in COCO17_SKELETON],
    }


# ----------------------------------------------------------------------------------------------
# Small validators
# ----------------------------------------------------------------------------------------------


def _is_int(x: Any) -> bool:
    """A JSON integer that fits int64 (ids, sizes); bools are not integers here."""
    return isinstance(x, int) and not isinstance(x, bool) and -(2**63) <= x < 2**63


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _numbers(x: Any, n: int, file: str, field: str) -> list[float]:
    if not isinstance(x, list):
        raise DataError(file, field, f"expected a list of {n} numbers, got {type(x).__name__}")
    if len(x) != n:
        raise DataError(file, field, f"expected {n} numbers, got {len(x)}")
    for k, v in enumerate(x):
        if not _is_number(v):
            raise DataError(file, f"{field}[{k}]", f"expected a number, got {v!r}")
        if not math.isfinite(v):
            raise DataError(file, f"{field}[{k}]", f"expected a finite number, got {v!r}")
    return x


def _check_stem(stem: str, file: str, field: str) -> None:
    if not isinstance(stem, str) or not stem:
        raise DataError(file, field, f"expected a non-empty string, got {stem!r}")
    parts = stem.split("/")
    if stem.startswith("/") or "\\" in stem or any(p in ("", ".", "..") for p in parts) or "\n" in stem:
        raise DataError(file, field, f"{stem!r} must be a relative path without '..', '\\' or empty parts")


def _stem_of(file_name: str) -> str:
    return os.path.splitext(file_name)[0]


def _K_from_json(cam: Any, file: str, field: str) -> np.ndarray:
    if not isinstance(cam, dict) or "K" not in cam:
        raise DataError(file, field, 'expected {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}')
    K = cam["K"]
    if not isinstance(K, list) or len(K) != 3:
        raise DataError(file, f"{field}.K", "expected a 3x3 list of lists")
    rows = [_numbers(r, 3, file, f"{field}.K[{i}]") for i, r in enumerate(K)]
    return _check_K(np.asarray(rows, dtype=np.float64), file, f"{field}.K").astype(np.float32)


def _check_K(K: np.ndarray, file: str, field: str) -> np.ndarray:
    if K.shape != (3, 3):
        raise DataError(file, field, f"expected shape (3, 3), got {K.shape}")
    if not np.isfinite(K).all():
        raise DataError(file, field, "contains NaN or inf")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or np.any(np.abs(K[1, :1]) > 1e-6):
        raise DataError(file, field, f"expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(file, field, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


# ----------------------------------------------------------------------------------------------
# annotations.json
# ----------------------------------------------------------------------------------------------


IMAGE_KEYS = frozenset({"id", "file_name", "width", "height", "camera"})
ANNOTATION_KEYS = frozenset(
    {"id", "image_id", "category_id", "keypoints", "num_keypoints", "bbox", "iscrowd", "area"}
)


@dataclass
class _Table:
    file_names: list[str]
    stems: list[str]
    image_ids: np.ndarray  # (N,) int64
    widths: np.ndarray  # (N,) int64
    heights: np.ndarray  # (N,) int64
    keypoints: np.ndarray  # (N, 17, 3) float32
    bboxes: np.ndarray  # (N, 4) float32
    K: np.ndarray  # (N, 3, 3) float32, NaN where unknown
    has_K: np.ndarray  # (N,) bool
    extras: list[dict[str, Any]]  # per row: {"image": {...}, "annotation": {...}} non-FORMAT.md keys


def parse_annotations(obj: Any, file: str = ANNOTATIONS) -> _Table:
    """Validate a loaded annotations.json object (every field FORMAT.md lists) -> column table."""
    if not isinstance(obj, dict):
        raise DataError(file, None, f"expected a JSON object, got {type(obj).__name__}")
    for key in ("images", "annotations", "categories"):
        if key not in obj:
            raise DataError(file, key, "missing")
        if not isinstance(obj[key], list):
            raise DataError(file, key, f"expected a list, got {type(obj[key]).__name__}")
    cats = obj["categories"]
    person = [c for c in cats if isinstance(c, dict) and c.get("id") == 1]
    if not person:
        raise DataError(file, "categories", "no category with id 1 (person)")
    if "keypoints" in person[0] and list(person[0]["keypoints"]) != list(COCO17_NAMES):
        raise DataError(
            file,
            "categories[id=1].keypoints",
            f"expected the 17 COCO names in COCO order, got {person[0]['keypoints']!r}",
        )

    images = obj["images"]
    n = len(images)
    file_names: list[str] = []
    stems: list[str] = []
    ids = np.zeros(n, np.int64)
    widths = np.zeros(n, np.int64)
    heights = np.zeros(n, np.int64)
    K = np.full((n, 3, 3), np.nan, np.float32)
    has_K = np.zeros(n, bool)
    row_of_id: dict[int, int] = {}
    seen_stems: dict[str, int] = {}
    for i, im in enumerate(images):
        f = f"images[{i}]"
        if not isinstance(im, dict):
            raise DataError(file, f, f"expected an object, got {type(im).__name__}")
        for key in ("id", "file_name", "width", "height"):
            if key not in im:
                raise DataError(file, f"{f}.{key}", "missing")
        if not _is_int(im["id"]):
            raise DataError(file, f"{f}.id", f"expected an integer, got {im['id']!r}")
        if im["id"] in row_of_id:
            raise DataError(
                file, f"{f}.id", f"duplicate image id {im['id']} (also images[{row_of_id[im['id']]}])"
            )
        fn = im["file_name"]
        _check_stem(fn, file, f"{f}.file_name")
        stem = _stem_of(fn)
        if stem in seen_stems:
            raise DataError(file, f"{f}.file_name", f"stem {stem!r} also used by images[{seen_stems[stem]}]")
        for key in ("width", "height"):
            v = im[key]
            if not _is_int(v) or v <= 0:
                raise DataError(file, f"{f}.{key}", f"expected a positive integer, got {v!r}")
        if "camera" in im and im["camera"] is not None:
            K[i] = _K_from_json(im["camera"], file, f"{f}.camera")
            has_K[i] = True
        row_of_id[im["id"]] = i
        seen_stems[stem] = i
        ids[i] = im["id"]
        widths[i] = im["width"]
        heights[i] = im["height"]
        file_names.append(fn)
        stems.append(stem)

    kps = np.zeros((n, NUM_KEYPOINTS, 3), np.float32)
    bboxes = np.zeros((n, 4), np.float32)
    annotated = np.full(n, -1, np.int64)
    for j, ann in enumerate(obj["annotations"]):
        f = f"annotations[{j}]"
        if not isinstance(ann, dict):
            raise DataError(file, f, f"expected an object, got {type(ann).__name__}")
        for key in ("image_id", "keypoints", "bbox"):
            if key not in ann:
                raise DataError(file, f"{f}.{key}", "missing")
        if "category_id" in ann and ann["category_id"] != 1:
            raise DataError(file, f"{f}.category_id", f"expected 1 (person), got {ann['category_id']!r}")
        iid = ann["image_id"]
        if not _is_int(iid) or iid not in row_of_id:
            raise DataError(file, f"{f}.image_id", f"{iid!r} is not the id of an entry of images")
        row = row_of_id[iid]
        if annotated[row] >= 0:
            raise DataError(
                file,
                f"{f}.image_id",
                f"image {iid} already has annotations[{annotated[row]}] (exactly one person per image)",
            )
        vals = np.asarray(
            _numbers(ann["keypoints"], 3 * NUM_KEYPOINTS, file, f"{f}.keypoints"), np.float64
        ).reshape(-1, 3)
        bad = np.nonzero(~np.isin(vals[:, 2], (0, 1, 2)))[0]
        if bad.size:
            k = int(bad[0])
            raise DataError(
                file,
                f"{f}.keypoints",
                f"keypoint {k} ({COCO17_NAMES[k]}) has v={ann['keypoints'][3 * k + 2]!r}: expected 0, 1 or 2",
            )
        bbox = np.asarray(_numbers(ann["bbox"], 4, file, f"{f}.bbox"), np.float64)
        if bbox[2] < 0 or bbox[3] < 0:
            raise DataError(file, f"{f}.bbox", f"width and height must be >= 0, got {bbox.tolist()}")
        kps[row] = vals
        bboxes[row] = bbox
        annotated[row] = j
    missing = np.nonzero(annotated < 0)[0]
    if missing.size:
        i = int(missing[0])
        raise DataError(
            file,
            f"images[{i}]",
            f"image id {ids[i]} ({file_names[i]}) has no annotation (exactly one person per image)",
        )
    extras = []
    for i in range(n):
        ann = obj["annotations"][int(annotated[i])]
        extras.append({
            "image": {k: v for k, v in images[i].items() if k not in IMAGE_KEYS},
            "annotation": {k: v for k, v in ann.items() if k not in ANNOTATION_KEYS},
        })
    return _Table(file_names, stems, ids, widths, heights, kps, bboxes, K, has_K, extras)


def _read_json(path: Path, label: str) -> Any:
    if not path.is_file():
        raise DataFileNotFound(label, None, "file not found" if not path.exists() else "not a file")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(label, None, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except RecursionError:
        raise DataError(label, None, "JSON nested too deeply") from None
    except UnicodeDecodeError as e:
        raise DataError(label, None, f"not UTF-8 text ({e.reason})") from None


def _files_under(d: Path) -> set[str]:
    """Relative paths ('/'-separated) of the files under directory d (empty if it does not exist)."""
    out: set[str] = set()
    if not d.is_dir():
        return out
    for dirpath, _dirs, files in os.walk(d):
        rel = os.path.relpath(dirpath, d)
        prefix = "" if rel == "." else rel.replace(os.sep, "/") + "/"
        out.update(prefix + f for f in files)
    return out


# ----------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Item:
    """One image and its person. ``keypoints`` (17, 3) float32 (x, y, v) pixels; ``bbox`` (4,) float32
    (x, y, w, h) pixels; ``K`` (3, 3) float32 or None."""

    index: int
    stem: str
    file_name: str
    image_id: int
    width: int
    height: int
    keypoints: np.ndarray
    bbox: np.ndarray
    K: np.ndarray | None
    has_image: bool
    has_mask: bool
    has_gt: bool


class Dataset:
    """A dataset directory (FORMAT.md). annotations.json is read and validated on construction;
    images, masks and ground truth load lazily.

    Column arrays (all items, in annotations.json ``images`` order): ``keypoints`` (N, 17, 3),
    ``bboxes`` (N, 4), ``K`` (N, 3, 3) (NaN where unknown), ``has_K``/``has_image``/``has_mask``/
    ``has_gt`` (N,) bool, ``widths``/``heights``/``image_ids`` (N,) int64.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.annotations_path = self.root / ANNOTATIONS
        if not self.root.is_dir():
            raise DataFileNotFound(str(self.root), None, "dataset directory not found")
        label = str(self.annotations_path)
        t = parse_annotations(_read_json(self.annotations_path, label), label)
        self.stems: list[str] = t.stems
        self.file_names: list[str] = t.file_names
        self.image_ids = t.image_ids
        self.widths = t.widths
        self.heights = t.heights
        self.keypoints = t.keypoints
        self.bboxes = t.bboxes
        self.K = t.K
        self.has_K = t.has_K
        self._extras = t.extras
        images = _files_under(self.root / IMAGES_DIR)
        masks = _files_under(self.root / MASKS_DIR)
        gts = _files_under(self.root / GT_DIR)
        self.has_image = np.array([fn in images for fn in t.file_names], bool)
        self.has_mask = np.array([s + ".png" in masks for s in t.stems], bool)
        self.has_gt = np.array([s + ".npz" in gts for s in t.stems], bool)
        self._index = {s: i for i, s in enumerate(t.stems)}

    def __len__(self) -> int:
        return len(self.stems)

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.root)!r}, items={len(self)}, images={int(self.has_image.sum())}, "
            f"masks={int(self.has_mask.sum())}, gt={int(self.has_gt.sum())})"
        )

    def __iter__(self) -> Iterator[Item]:
        return (self.item(i) for i in range(len(self)))

    @property
    def items(self) -> list[Item]:
        """All items, in order (each with its ``stem``)."""
        return [self.item(i) for i in range(len(self))]

    def index(self, stem: str) -> int:
        """Row of an item by stem (KeyError if absent)."""
        try:
            return self._index[stem]
        except KeyError:
            raise KeyError(f"{self.annotations_path}: no item with stem {stem!r}") from None

    def _row(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.root}: item index {i} out of range for {n} items")
        return i % n

    def item(self, i: int) -> Item:
        i = self._row(i)
        return Item(
            index=i,
            stem=self.stems[i],
            file_name=self.file_names[i],
            image_id=int(self.image_ids[i]),
            width=int(self.widths[i]),
            height=int(self.heights[i]),
            keypoints=self.keypoints[i].copy(),
            bbox=self.bboxes[i].copy(),
            K=self.K[i].copy() if self.has_K[i] else None,
            has_image=bool(self.has_image[i]),
            has_mask=bool(self.has_mask[i]),
            has_gt=bool(self.has_gt[i]),
        )

    def extras(self, i: int) -> dict[str, dict[str, Any]]:
        """Keys of item i beyond FORMAT.md's: ``{"image": {...}, "annotation": {...}}`` (e.g. the
        ``source`` photo and ``keypoint_scores`` that ``everybody detect`` writes; see the README)."""
        e = self._extras[self._row(i)]
        return {"image": dict(e["image"]), "annotation": dict(e["annotation"])}

    # paths ------------------------------------------------------------------------------------
    def image_path(self, i: int) -> Path:
        return self.root / IMAGES_DIR / self.file_names[self._row(i)]

    def mask_path(self, i: int) -> Path:
        return self.root / MASKS_DIR / (self.stems[self._row(i)] + ".png")

    def gt_path(self, i: int) -> Path:
        return self.root / GT_DIR / (self.stems[self._row(i)] + ".npz")

    # lazy loading -----------------------------------------------------------------------------
    def load_image(self, i: int) -> np.ndarray:
        """uint8 (H, W, 3) RGB pixels as stored (no EXIF rotation); checks the size against width/height."""
        from PIL import Image

        i = self._row(i)
        path = self.image_path(i)
        if not path.is_file():
            raise DataFileNotFound(
                str(path), None, f"image of item {self.stems[i]!r} (images[{i}].file_name) not found"
            )
        try:
            with Image.open(path) as img:
                arr = np.asarray(img.convert("RGB"))
        except OSError as e:
            raise DataError(str(path), None, f"cannot read image: {e}") from None
        self._check_size(arr.shape[:2], i, path, "image")
        return arr

    def load_mask(self, i: int) -> tuple[np.ndarray, MaskKind]:
        """(labels uint8 (H, W), kind): part labels 0..6 ("parts") or a 0/255 silhouette ("silhouette").

        An all-zero mask counts as "parts". Raises DataError for a wrong size, a non one-channel
        image or labels outside 0..6 that do not form a pure 0/255 silhouette.
        """
        from PIL import Image

        i = self._row(i)
        path = self.mask_path(i)
        if not path.is_file():
            raise DataFileNotFound(str(path), None, f"mask of item {self.stems[i]!r} not found")
        try:
            with Image.open(path) as img:
                if img.mode == "1":
                    arr = np.asarray(img.convert("L"))
                elif img.mode in ("L", "P"):
                    arr = np.asarray(img)  # "P": palette indices are the labels
                else:
                    raise DataError(
                        str(path), None, f"expected an 8-bit one-channel PNG (mode L), got mode {img.mode}"
                    )
        except OSError as e:
            raise DataError(str(path), None, f"cannot read mask: {e}") from None
        self._check_size(arr.shape[:2], i, path, "mask")
        return arr, check_mask(arr, str(path))

    def load_gt(self, i: int) -> dict[str, Any]:
        """Validated ground truth of item i (see ``read_gt``)."""
        return read_gt(self.gt_path(i))

    def _check_size(self, hw: tuple[int, ...], i: int, path: Path, what: str) -> None:
        H, W = int(self.heights[i]), int(self.widths[i])
        if tuple(hw) != (H, W):
            raise DataError(
                str(path),
                None,
                f"{what} is {hw[1]}x{hw[0]} (WxH) but annotations.json images[{i}] says {W}x{H}",
            )

    def validate_files(self, images: bool = True, masks: bool = True, gt: bool = True) -> None:
        """Load and check every present image / mask / gt file (slow; for a `validate` command)."""
        for i in range(len(self)):
            if images and self.has_image[i]:
                self.load_image(i)
            if masks and self.has_mask[i]:
                self.load_mask(i)
            if gt and self.has_gt[i]:
                self.load_gt(i)


def check_mask(labels: np.ndarray, file: str = "mask") -> MaskKind:
    """Kind of a uint8 label map: "parts" if all labels are in 0..6, "silhouette" if 0/255 only
    (with some 255); anything else raises DataError."""
    counts = np.bincount(labels.reshape(-1), minlength=256)
    present = np.nonzero(counts)[0]
    if present.size == 0 or present.max() <= MAX_LABEL:
        return "parts"
    if set(present.tolist()) <= {0, SILHOUETTE}:
        return "silhouette"
    bad = [int(v) for v in present if v > MAX_LABEL][:8]
    raise DataError(
        file, None, f"labels {bad} outside 0..{MAX_LABEL} (and not a pure 0/{SILHOUETTE} silhouette)"
    )


# ----------------------------------------------------------------------------------------------
# Torch wrapper and batches
# ----------------------------------------------------------------------------------------------


_KIND_CODE = {"parts": 1, "silhouette": 2}


class TorchDataset(torch.utils.data.Dataset):
    """``torch.utils.data.Dataset`` over a ``Dataset``: item i -> dict of tensors.

    Keys: ``index`` () long, ``stem`` str, ``keypoints`` (17, 3) float32, ``bbox`` (4,) xywh,
    ``box`` (3,) square crop box (cx, cy, size) = ``crop_box_from_bbox(bbox, box_scale)``, ``K``
    (3, 3) float32 (NaN when unknown), ``has_K`` () bool, ``size`` (2,) long (W, H); with masks
    != "none": ``mask`` ((H, W) uint8 labels 0..6 / 255, or (7, H, W) float32 one-hot where a
    silhouette's foreground is all-zero and a missing mask is all-zero), ``mask_kind`` () long
    (0 none, 1 parts, 2 silhouette), ``silhouette`` (H, W) float32 foreground; with images=True:
    ``image`` (3, H, W) float32 in [0, 1].
    """

    def __init__(
        self,
        ds: Dataset | str | os.PathLike[str],
        masks: MaskMode = "labels",
        images: bool = False,
        box_scale: float = 1.2,
    ) -> None:
        if masks not in ("labels", "onehot", "none"):
            raise ValueError(f"masks: expected 'labels', 'onehot' or 'none', got {masks!r}")
        self.ds = ds if isinstance(ds, Dataset) else Dataset(ds)
        self.masks: MaskMode = masks
        self.images = images
        self.box_scale = box_scale

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict[str, Any]:
        b = load_batch(self.ds, [int(i)], masks=self.masks, images=self.images, box_scale=self.box_scale)
        return {k: v[0] for k, v in b.items()}


def load_batch(
    ds: Dataset,
    indices: Sequence[int],
    masks: MaskMode = "labels",
    images: bool = False,
    box_scale: float = 1.2,
    ragged: bool = False,
) -> dict[str, Any]:
    """Stacked tensors for items ``indices`` (keys of ``TorchDataset`` with a leading batch axis;
    ``stem`` is a list). Only file loading happens per item; everything else is array slicing.

    Images of different sizes cannot be stacked: then ``ragged=True`` returns ``mask`` (labels
    mode only), ``silhouette`` and ``image`` as lists of per-item tensors, and ``ragged=False``
    raises DataError."""
    from everybody.camera import crop_box_from_bbox

    idx = np.asarray(indices, np.int64)
    if idx.size and (idx.min() < -len(ds) or idx.max() >= len(ds)):
        raise IndexError(f"{ds.root}: item index out of range for {len(ds)} items")
    idx = idx % max(len(ds), 1)
    bbox = torch.from_numpy(ds.bboxes[idx])
    out: dict[str, Any] = {
        "index": torch.from_numpy(idx),
        "stem": [ds.stems[i] for i in idx],
        "keypoints": torch.from_numpy(ds.keypoints[idx]),
        "bbox": bbox,
        "box": crop_box_from_bbox(bbox, box_scale),
        "K": torch.from_numpy(ds.K[idx]),
        "has_K": torch.from_numpy(ds.has_K[idx]),
        "size": torch.from_numpy(np.stack([ds.widths[idx], ds.heights[idx]], -1)),
    }
    if masks != "none":
        labels, kinds = [], np.zeros(idx.size, np.int64)
        for b, i in enumerate(idx):
            if ds.has_mask[i]:
                lab, kind = ds.load_mask(int(i))
                kinds[b] = _KIND_CODE[kind]
            else:
                lab = np.zeros((int(ds.heights[i]), int(ds.widths[i])), np.uint8)
            labels.append(lab)
        kind_t = torch.from_numpy(kinds)
        out["mask_kind"] = kind_t
        if ragged and masks == "labels" and len({a.shape for a in labels}) > 1:
            out["mask"] = [torch.from_numpy(np.ascontiguousarray(a).copy()) for a in labels]
            out["silhouette"] = [(m > 0).float() for m in out["mask"]]
        elif masks == "labels":
            lab_t = torch.from_numpy(_stack(labels, ds, idx, "mask"))
            out["silhouette"] = (lab_t > 0).float()
            out["mask"] = lab_t
        else:
            lab_t = torch.from_numpy(_stack(labels, ds, idx, "mask"))
            out["silhouette"] = (lab_t > 0).float()
            # silhouette foreground (255) matches no class; items without a mask are all-zero
            classes = torch.arange(MAX_LABEL + 1, dtype=lab_t.dtype).view(1, -1, 1, 1)
            onehot = (lab_t[:, None] == classes) & (kind_t > 0).view(-1, 1, 1, 1)
            out["mask"] = onehot.float()
    if images:
        arrays = [ds.load_image(int(i)) for i in idx]
        if ragged and len({a.shape for a in arrays}) > 1:
            out["image"] = [torch.from_numpy(a).permute(2, 0, 1).float().div_(255.0) for a in arrays]
        else:
            pix = _stack(arrays, ds, idx, "image")
            out["image"] = torch.from_numpy(pix).permute(0, 3, 1, 2).float().div_(255.0)
    return out


def _stack(arrays: list[np.ndarray], ds: Dataset, idx: np.ndarray, what: str) -> np.ndarray:
    shapes = {a.shape for a in arrays}
    if len(shapes) > 1:
        raise DataError(
            str(ds.root),
            what,
            f"items {[ds.stems[i] for i in idx[:4]]}... have different sizes {sorted(shapes)[:3]}; "
            "load them with ragged=True (everybody fit does)",
        )
    if not arrays:
        return np.zeros((0, 0, 0), np.uint8)
    return np.stack(arrays)


def iter_batches(
    ds: Dataset | TorchDataset,
    batch_size: int,
    *,
    masks: MaskMode | None = None,
    images: bool | None = None,
    shuffle: bool = False,
    seed: int = 0,
    drop_last: bool = False,
    indices: Sequence[int] | None = None,
    box_scale: float | None = None,
) -> Iterator[dict[str, Any]]:
    """Yield stacked batches (see ``load_batch``) of ``batch_size`` items, in order or shuffled with
    ``seed``. For a TorchDataset its masks/images/box_scale settings are the defaults."""
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    if isinstance(ds, TorchDataset):
        base, masks_d, images_d, scale_d = ds.ds, ds.masks, ds.images, ds.box_scale
    else:
        base, masks_d, images_d, scale_d = ds, "labels", False, 1.2
    order = np.arange(len(base)) if indices is None else np.asarray(indices, np.int64)
    if shuffle:
        order = np.random.default_rng(seed).permutation(order)
    for start in range(0, len(order), batch_size):
        chunk = order[start : start + batch_size]
        if drop_last and len(chunk) < batch_size:
            return
        yield load_batch(
            base,
            chunk.tolist(),
            masks=masks if masks is not None else masks_d,
            images=images if images is not None else images_d,
            box_scale=box_scale if box_scale is not None else scale_d,
        )


# ----------------------------------------------------------------------------------------------
# Ground truth / fit npz schema
# ----------------------------------------------------------------------------------------------

GT_ARRAY_KEYS = ("joints3d", "vertices", "rest_vertices", "K")
GT_STR_KEYS = ("body_model", "params")
GT_OPTIONAL_STR_KEYS = ("anthropometry",)


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _float_array(x: Any, shape: tuple[int | None, ...], file: str, field: str) -> np.ndarray:
    arr = _to_numpy(x)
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
        "joints3d": _float_array(joints3d, (NUM_KEYPOINTS, 3), file, "joints3d"),
        "vertices": _float_array(vertices, (None, 3), file, "vertices"),
        "rest_vertices": _float_array(rest_vertices, (None, 3), file, "rest_vertices"),
    }
    if out["vertices"].shape != out["rest_vertices"].shape:
        raise DataError(
            file, "rest_vertices", f"shape {out['rest_vertices'].shape} != vertices {out['vertices'].shape}"
        )
    out["K"] = _check_K(_float_array(K, (3, 3), file, "K"), file, "K")
    if not isinstance(body_model, str) or not body_model:
        raise DataError(file, "body_model", f"expected a non-empty string, got {body_model!r}")
    out["body_model"] = np.array(body_model)
    out["params"] = np.array(_json_text(params, file, "params"))
    if anthropometry is not None:
        out["anthropometry"] = np.array(_json_text(anthropometry, file, "anthropometry"))
    for key, val in (extra or {}).items():
        if key in out or key in GT_ARRAY_KEYS + GT_STR_KEYS + GT_OPTIONAL_STR_KEYS:
            raise DataError(file, f"extra.{key}", "clashes with a schema key")
        arr = _to_numpy(val)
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
        "joints3d": _float_array(raw["joints3d"], (NUM_KEYPOINTS, 3), file, "joints3d"),
        "vertices": _float_array(raw["vertices"], (None, 3), file, "vertices"),
        "rest_vertices": _float_array(raw["rest_vertices"], (None, 3), file, "rest_vertices"),
    }
    if out["vertices"].shape != out["rest_vertices"].shape:
        raise DataError(
            file, "rest_vertices", f"shape {out['rest_vertices'].shape} != vertices {out['vertices'].shape}"
        )
    out["K"] = _check_K(_float_array(raw["K"], (3, 3), file, "K"), file, "K")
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


# ----------------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------------


def _round(x: float, decimals: int) -> float:
    v = round(float(x), decimals)
    return 0.0 if v == 0 else v  # no "-0.0"


def _image_ext(data: bytes) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    raise ValueError("encoded image bytes are neither PNG nor JPEG")


class DatasetWriter:
    """Write a dataset directory item by item, resumably.

    ``add`` writes the item's image / mask / gt files atomically at once and keeps its annotation in
    memory; ``flush`` (and ``close``, and leaving a ``with`` block) rewrites annotations.json
    atomically. Opening an existing root keeps its items (``done_stems``), so a generator can add
    items in chunks, flush after each, and resume after a crash: items whose files were written
    but not flushed are simply added again. Output is byte-deterministic: ids are 1..N in order of
    addition, pixels are rounded to ``KEYPOINT_DECIMALS`` decimals, keypoints with v = 0 are
    written as (0, 0, 0), JSON keys are sorted.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._label = f"DatasetWriter({self.root})"
        self._entries: dict[str, dict[str, Any]] = {}
        if (self.root / ANNOTATIONS).exists():
            ds = Dataset(self.root)
            for i in range(len(ds)):
                it = ds.item(i)
                self._entries[it.stem] = self._entry(
                    it.stem, it.file_name, it.keypoints, it.bbox, it.width, it.height, it.K, ds.extras(i)
                )
        self._dirty = False
        self.closed = False

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._entries)

    def done_stems(self) -> set[str]:
        """Stems already recorded (from a previous run's annotations.json or added since)."""
        return set(self._entries)

    def _entry(
        self,
        stem: str,
        file_name: str,
        keypoints: Any,
        bbox: Any,
        width: int,
        height: int,
        K: Any,
        extras: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> dict[str, Any]:
        lab = self._label
        f = f"add(stem={stem!r})"
        _check_stem(stem, lab, f"{f}.stem")
        extra = {"image": dict((extras or {}).get("image") or {}),
                 "annotation": dict((extras or {}).get("annotation") or {})}
        for where, reserved in (("image", IMAGE_KEYS), ("annotation", ANNOTATION_KEYS)):
            clash = sorted(set(extra[where]) & reserved)
            if clash:
                raise DataError(lab, f"{f}.extras.{where}", f"keys {clash} are FORMAT.md fields")
            try:
                json_dumps(extra[where])
            except (TypeError, ValueError) as e:
                raise DataError(lab, f"{f}.extras.{where}", f"not JSON-serialisable: {e}") from None
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise DataError(lab, f"{f}.{name}", f"expected a positive integer, got {v!r}")
        kp = _to_numpy(keypoints).astype(np.float64)
        if kp.shape != (NUM_KEYPOINTS, 3):
            raise DataError(lab, f"{f}.keypoints", f"expected shape (17, 3) (x, y, v), got {tuple(kp.shape)}")
        if not np.isfinite(kp).all():
            raise DataError(lab, f"{f}.keypoints", "contains NaN or inf")
        if not np.isin(kp[:, 2], (0, 1, 2)).all():
            raise DataError(
                lab, f"{f}.keypoints", f"v must be 0, 1 or 2, got {sorted(set(kp[:, 2].tolist()))}"
            )
        if bbox is None:
            vis = kp[:, 2] > 0
            if vis.any():
                lo, hi = kp[vis, :2].min(0), kp[vis, :2].max(0)
                bb = np.concatenate([lo, hi - lo])
            else:
                bb = np.array([0.0, 0.0, float(width), float(height)])
        else:
            bb = _to_numpy(bbox).astype(np.float64).reshape(-1)
        if bb.shape != (4,) or not np.isfinite(bb).all() or bb[2] < 0 or bb[3] < 0:
            raise DataError(
                lab, f"{f}.bbox", f"expected 4 finite numbers (x, y, w >= 0, h >= 0), got {bb.tolist()}"
            )
        flat: list[float | int] = []
        for x, y, v in kp:
            if v == 0:
                flat += [0, 0, 0]
            else:
                flat += [_round(x, KEYPOINT_DECIMALS), _round(y, KEYPOINT_DECIMALS), int(v)]
        entry: dict[str, Any] = {
            "stem": stem,
            "file_name": file_name,
            "width": int(width),
            "height": int(height),
            "keypoints": flat,
            "num_keypoints": int((kp[:, 2] > 0).sum()),
            "bbox": [_round(b, KEYPOINT_DECIMALS) for b in bb],
            "K": None,
            "extras": extra,
        }
        if K is not None:
            Km = _check_K(_float_array(K, (3, 3), lab, f"{f}.K").astype(np.float64), lab, f"{f}.K")
            entry["K"] = [[_round(v, K_DECIMALS) for v in row] for row in Km]
        return entry

    def add(
        self,
        stem: str,
        keypoints: Any,
        bbox: Any,
        width: int,
        height: int,
        K: Any = None,
        image: np.ndarray | bytes | None = None,
        mask: np.ndarray | None = None,
        gt: Mapping[str, Any] | None = None,
        file_name: str | None = None,
        replace: bool = False,
        extras: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        """Add one item. keypoints (17, 3) (x, y, v) pixels; bbox (x, y, w, h) or None (tight box
        of the labelled keypoints); K (3, 3) or None; image uint8 (H, W, 3) (saved as PNG) or
        encoded PNG/JPEG bytes; mask uint8 (H, W) labels 0..6 or 0/255 (bool = silhouette); gt:
        keyword arguments of ``write_gt``. ``file_name`` defaults to ``<stem>.png`` (``.jpg`` for
        JPEG bytes). A stem already present raises DataError unless ``replace``. ``extras``:
        ``{"image": {...}, "annotation": {...}}`` JSON keys beyond FORMAT.md's, written into the
        item's images / annotations entries (``Dataset.extras`` reads them back)."""
        if self.closed:
            raise DataError(self._label, "add", "writer is closed")
        lab, f = self._label, f"add(stem={stem!r})"
        if stem in self._entries and not replace:
            raise DataError(lab, f"{f}.stem", "already in the dataset (pass replace=True to overwrite)")
        if file_name is None:
            file_name = stem + (_image_ext(image) if isinstance(image, bytes) else ".png")
        _check_stem(file_name, lab, f"{f}.file_name")
        if _stem_of(file_name) != stem:
            raise DataError(lab, f"{f}.file_name", f"{file_name!r} does not have stem {stem!r}")
        entry = self._entry(stem, file_name, keypoints, bbox, width, height, K, extras)
        H, W = entry["height"], entry["width"]
        # validate everything before writing anything
        img_arr = None
        if isinstance(image, bytes):
            self._check_encoded(image, W, H, f)
        elif image is not None:
            img_arr = _to_numpy(image)
            if img_arr.dtype != np.uint8 or img_arr.shape != (H, W, 3):
                raise DataError(
                    lab,
                    f"{f}.image",
                    f"expected uint8 ({H}, {W}, 3), got {img_arr.dtype} {tuple(img_arr.shape)}",
                )
        mask_arr = None
        if mask is not None:
            mask_arr = _to_numpy(mask)
            if mask_arr.dtype == bool:
                mask_arr = mask_arr.astype(np.uint8) * SILHOUETTE
            if mask_arr.shape != (H, W):
                raise DataError(lab, f"{f}.mask", f"expected shape ({H}, {W}), got {tuple(mask_arr.shape)}")
            if mask_arr.dtype != np.uint8:
                if mask_arr.dtype.kind not in "iu" or mask_arr.min() < 0 or mask_arr.max() > 255:
                    raise DataError(lab, f"{f}.mask", f"expected uint8 labels, got {mask_arr.dtype}")
                mask_arr = mask_arr.astype(np.uint8)
            check_mask(mask_arr, f"{lab}: {f}.mask")
        gt_data = None
        if gt is not None:
            try:
                gt_data = gt_arrays(**dict(gt), file=f"{lab}: {f}.gt")
            except TypeError as e:
                raise DataError(lab, f"{f}.gt", f"bad keys: {e}") from None
        if isinstance(image, bytes):
            atomic_write_bytes(self.root / IMAGES_DIR / file_name, image)
        elif img_arr is not None:
            if not file_name.lower().endswith(".png"):
                raise DataError(lab, f"{f}.file_name", "arrays are saved as PNG: file_name must end in .png")
            save_png_atomic(self.root / IMAGES_DIR / file_name, img_arr)
        if mask_arr is not None:
            save_png_atomic(self.root / MASKS_DIR / (stem + ".png"), mask_arr)
        if gt_data is not None:
            save_npz_atomic(self.root / GT_DIR / (stem + ".npz"), gt_data)
        self._entries[stem] = entry
        self._dirty = True

    def remove(self, stem: str) -> bool:
        """Drop an item and delete its image, mask and gt files; False if it was not there."""
        entry = self._entries.pop(stem, None)
        if entry is None:
            return False
        for path in (self.root / IMAGES_DIR / entry["file_name"], self.root / MASKS_DIR / (stem + ".png"),
                     self.root / GT_DIR / (stem + ".npz")):  # fmt: skip
            path.unlink(missing_ok=True)
        self._dirty = True
        return True

    def _check_encoded(self, data: bytes, W: int, H: int, f: str) -> None:
        import io

        from PIL import Image

        try:
            _image_ext(data)
            with Image.open(io.BytesIO(data)) as img:
                size = img.size
        except (ValueError, OSError) as e:
            raise DataError(self._label, f"{f}.image", f"cannot decode image bytes: {e}") from None
        if size != (W, H):
            raise DataError(
                self._label, f"{f}.image", f"image is {size[0]}x{size[1]} but width/height say {W}x{H}"
            )

    def to_json(self) -> dict[str, Any]:
        """The annotations.json object of the items recorded so far."""
        images, anns = [], []
        for k, e in enumerate(self._entries.values(), start=1):
            im: dict[str, Any] = {
                "id": k,
                "file_name": e["file_name"],
                "width": e["width"],
                "height": e["height"],
            }
            if e["K"] is not None:
                im["camera"] = {"K": e["K"]}
            im.update(e["extras"]["image"])
            images.append(im)
            bb = e["bbox"]
            ann = {
                "id": k,
                "image_id": k,
                "category_id": 1,
                "keypoints": e["keypoints"],
                "num_keypoints": e["num_keypoints"],
                "bbox": bb,
                "iscrowd": 0,
                "area": _round(bb[2] * bb[3], KEYPOINT_DECIMALS),
            }
            ann.update(e["extras"]["annotation"])
            anns.append(ann)
        return {"images": images, "annotations": anns, "categories": [coco_category()]}

    def flush(self) -> None:
        """Rewrite annotations.json atomically with every item recorded so far."""
        atomic_write_json(self.root / ANNOTATIONS, self.to_json())
        self._dirty = False

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self.closed = True
