"""annotations.json (FORMAT.md): COCO person keypoints, one annotation per image; constants and validation.

Pixels: origin at the top-left corner of the top-left pixel. Keypoints are (17, 3) float32 rows
(x, y, v) in COCO-17 order, v in {0, 1, 2}. ``parse_image`` is the rule for one ``images``
entry; ``parse_annotations`` applies it to every entry, checks the annotations and returns an
``AnnotationTable``; ``parse_image_entries`` applies it entry by entry and reports the entries that
break it (the view of ``everybody eval``). Every problem raises ``DataError`` with a one-line
message naming the file and the field.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from everybody.body.keypoints import COCO17_NAMES, COCO17_SKELETON
from everybody.data.errors import DataError
from everybody.data.layout import ANNOTATIONS, check_stem, stem_of

__all__ = [
    "NUM_KEYPOINTS",
    "KEYPOINT_DECIMALS",
    "K_DECIMALS",
    "IMAGE_KEYS",
    "ANNOTATION_KEYS",
    "AnnotationTable",
    "ImageEntry",
    "coco_category",
    "is_int",
    "check_K",
    "parse_image",
    "parse_image_entries",
    "parse_annotations",
]

NUM_KEYPOINTS = len(COCO17_NAMES)
KEYPOINT_DECIMALS = 3  # pixels are written rounded to 1/1000 so annotations.json is byte-deterministic
K_DECIMALS = 6

IMAGE_KEYS = frozenset({"id", "file_name", "width", "height", "camera"})
ANNOTATION_KEYS = frozenset(
    {"id", "image_id", "category_id", "keypoints", "num_keypoints", "bbox", "iscrowd", "area"}
)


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


def is_int(x: Any) -> bool:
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


def check_K(K: np.ndarray, file: str, field: str) -> np.ndarray:
    """Check intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (finite, positive focal lengths)."""
    if K.shape != (3, 3):
        raise DataError(file, field, f"expected shape (3, 3), got {K.shape}")
    if not np.isfinite(K).all():
        raise DataError(file, field, "contains NaN or inf")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or np.any(np.abs(K[1, :1]) > 1e-6):
        raise DataError(file, field, f"expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(file, field, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _K_from_json(cam: Any, file: str, field: str) -> np.ndarray:
    if not isinstance(cam, dict) or "K" not in cam:
        raise DataError(file, field, 'expected {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}')
    K = cam["K"]
    if not isinstance(K, list) or len(K) != 3:
        raise DataError(file, f"{field}.K", "expected a 3x3 list of lists")
    rows = [_numbers(r, 3, file, f"{field}.K[{i}]") for i, r in enumerate(K)]
    return check_K(np.asarray(rows, dtype=np.float64), file, f"{field}.K").astype(np.float32)


# ----------------------------------------------------------------------------------------------
# images entries
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImageEntry:
    """One valid ``images`` entry: row ``index`` in ``images``, ``stem`` by the stem rule, ``K``
    (3, 3) float32 from ``camera.K`` or None."""

    index: int
    image_id: int
    file_name: str
    stem: str
    width: int
    height: int
    K: np.ndarray | None


def parse_image(im: Any, i: int, file: str = ANNOTATIONS) -> ImageEntry:
    """Check ``images[i]`` on its own (keys, integer id, file name, positive integer size, camera);
    uniqueness of ids and stems is checked by the callers."""
    f = f"images[{i}]"
    if not isinstance(im, dict):
        raise DataError(file, f, f"expected an object, got {type(im).__name__}")
    for key in ("id", "file_name", "width", "height"):
        if key not in im:
            raise DataError(file, f"{f}.{key}", "missing")
    if not is_int(im["id"]):
        raise DataError(file, f"{f}.id", f"expected an integer, got {im['id']!r}")
    fn = im["file_name"]
    check_stem(fn, file, f"{f}.file_name")
    for key in ("width", "height"):
        v = im[key]
        if not is_int(v) or v <= 0:
            raise DataError(file, f"{f}.{key}", f"expected a positive integer, got {v!r}")
    K = _K_from_json(im["camera"], file, f"{f}.camera") if im.get("camera") is not None else None
    return ImageEntry(i, im["id"], fn, stem_of(fn), im["width"], im["height"], K)


def parse_image_entries(obj: Any, file: str = ANNOTATIONS) -> tuple[list[ImageEntry], list[dict[str, str]]]:
    """The ``images`` entries of a loaded annotations.json that pass ``parse_image`` and share
    their stem and id with no other entry, and ``{"stem", "reason"}`` for every other entry (all
    entries of a duplicate, each named by its file name, or ``images[i]`` without one).
    Keypoint annotations are not read. Raises DataError only when ``images`` is not a list."""
    images = obj.get("images") if isinstance(obj, dict) else None
    if not isinstance(images, list):
        raise DataError(file, "images", "expected a list")
    failures: list[dict[str, str]] = []
    entries: list[ImageEntry] = []
    stem_rows: dict[str, list[int]] = defaultdict(list)
    id_rows: dict[int, list[int]] = defaultdict(list)
    for i, im in enumerate(images):
        try:
            e = parse_image(im, i, file)
        except DataError as err:
            name = im.get("file_name") if isinstance(im, dict) and isinstance(im.get("file_name"), str) else f"images[{i}]"
            failures.append({"stem": str(name), "reason": str(err)})
            continue
        id_rows[e.image_id].append(i)
        stem_rows[e.stem].append(i)
        entries.append(e)
    bad: dict[int, str] = {}
    for stem, where in stem_rows.items():
        if len(where) > 1:
            for i in where:
                bad[i] = str(DataError(file, f"images[{i}].file_name", f"stem {stem!r} is used by images{where}"))
    for iid, where in id_rows.items():
        if len(where) > 1:
            for i in where:
                bad.setdefault(i, str(DataError(file, f"images[{i}].id", f"duplicate image id {iid} (images{where})")))
    kept = []
    for e in entries:
        if e.index in bad:
            failures.append({"stem": e.stem, "reason": bad[e.index]})
        else:
            kept.append(e)
    return kept, failures


# ----------------------------------------------------------------------------------------------
# annotations.json
# ----------------------------------------------------------------------------------------------


@dataclass
class AnnotationTable:
    """A validated annotations.json as columns, in ``images`` order (N items)."""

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


def parse_annotations(obj: Any, file: str = ANNOTATIONS) -> AnnotationTable:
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
        e = parse_image(im, i, file)
        f = f"images[{i}]"
        if e.image_id in row_of_id:
            raise DataError(file, f"{f}.id", f"duplicate image id {e.image_id} (also images[{row_of_id[e.image_id]}])")
        if e.stem in seen_stems:
            raise DataError(file, f"{f}.file_name", f"stem {e.stem!r} also used by images[{seen_stems[e.stem]}]")
        if e.K is not None:
            K[i] = e.K
            has_K[i] = True
        row_of_id[e.image_id] = i
        seen_stems[e.stem] = i
        ids[i] = e.image_id
        widths[i] = e.width
        heights[i] = e.height
        file_names.append(e.file_name)
        stems.append(e.stem)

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
        if not is_int(iid) or iid not in row_of_id:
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
    return AnnotationTable(file_names, stems, ids, widths, heights, kps, bboxes, K, has_K, extras)
