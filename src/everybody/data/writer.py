"""``DatasetWriter``: write a dataset directory of FORMAT.md item by item, resumably and byte-deterministically."""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from everybody.body.parts import SILHOUETTE
from everybody.data.annotations import (
    ANNOTATION_KEYS,
    IMAGE_KEYS,
    K_DECIMALS,
    KEYPOINT_DECIMALS,
    NUM_KEYPOINTS,
    check_K,
    coco_category,
)
from everybody.data.dataset import Dataset
from everybody.data.errors import DataError
from everybody.data.layout import ANNOTATIONS, GT_DIR, IMAGES_DIR, MASKS_DIR, check_stem, stem_of
from everybody.data.masks import check_mask
from everybody.data.records import float_array, gt_arrays, to_numpy
from everybody.io_utils import (
    atomic_write_bytes,
    atomic_write_json,
    json_dumps,
    save_npz_atomic,
    save_png_atomic,
)

__all__ = ["DatasetWriter"]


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
        check_stem(stem, lab, f"{f}.stem")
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
        kp = to_numpy(keypoints).astype(np.float64)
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
            bb = to_numpy(bbox).astype(np.float64).reshape(-1)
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
            Km = check_K(float_array(K, (3, 3), lab, f"{f}.K").astype(np.float64), lab, f"{f}.K")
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
        check_stem(file_name, lab, f"{f}.file_name")
        if stem_of(file_name) != stem:
            raise DataError(lab, f"{f}.file_name", f"{file_name!r} does not have stem {stem!r}")
        entry = self._entry(stem, file_name, keypoints, bbox, width, height, K, extras)
        H, W = entry["height"], entry["width"]
        # validate everything before writing anything
        img_arr = None
        if isinstance(image, bytes):
            self._check_encoded(image, W, H, f)
        elif image is not None:
            img_arr = to_numpy(image)
            if img_arr.dtype != np.uint8 or img_arr.shape != (H, W, 3):
                raise DataError(
                    lab,
                    f"{f}.image",
                    f"expected uint8 ({H}, {W}, 3), got {img_arr.dtype} {tuple(img_arr.shape)}",
                )
        mask_arr = None
        if mask is not None:
            mask_arr = to_numpy(mask)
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
