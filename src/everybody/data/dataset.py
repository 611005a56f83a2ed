"""The dataset reader: a dataset directory of FORMAT.md (``everybody.data.layout``) as columns and items.

``Dataset(root)`` reads and validates annotations.json (``everybody.data.annotations``) on
construction; images, masks (``everybody.data.masks``) and ground truth
(``everybody.data.records``) load lazily, with their sizes checked against annotations.json.
Pixels: origin at the top-left corner of the top-left pixel. Every problem raises ``DataError``
with a one-line message naming the file and the field.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from everybody.data.annotations import NUM_KEYPOINTS, AnnotationTable, ImageEntry, parse_annotations
from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.layout import ANNOTATIONS, GT_DIR, IMAGES_DIR, MASKS_DIR, files_under, read_json
from everybody.data.masks import MaskKind, check_mask, read_mask
from everybody.data.records import read_gt

__all__ = ["Item", "Dataset"]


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
        root = Path(root)
        if not root.is_dir():
            raise DataFileNotFound(str(root), None, "dataset directory not found")
        label = str(root / ANNOTATIONS)
        self._set_table(root, parse_annotations(read_json(root / ANNOTATIONS, label), label))

    @classmethod
    def from_images(cls, root: str | os.PathLike[str], entries: list[ImageEntry]) -> Dataset:
        """A Dataset of the given ``images`` entries only (``parse_image_entries``), without
        keypoint annotations (keypoints and boxes are zero): the view of ``everybody eval``, which
        loads masks and ground truth with the rules of a full Dataset."""
        n = len(entries)
        table = AnnotationTable(
            file_names=[e.file_name for e in entries],
            stems=[e.stem for e in entries],
            image_ids=np.array([e.image_id for e in entries], np.int64),
            widths=np.array([e.width for e in entries], np.int64),
            heights=np.array([e.height for e in entries], np.int64),
            keypoints=np.zeros((n, NUM_KEYPOINTS, 3), np.float32),
            bboxes=np.zeros((n, 4), np.float32),
            K=np.stack([np.full((3, 3), np.nan, np.float32) if e.K is None else e.K for e in entries])
            if n else np.zeros((0, 3, 3), np.float32),
            has_K=np.array([e.K is not None for e in entries], bool),
            extras=[{"image": {}, "annotation": {}} for _ in entries],
        )
        ds = cls.__new__(cls)
        ds._set_table(Path(root), table)
        return ds

    def _set_table(self, root: Path, t: AnnotationTable) -> None:
        self.root = root
        self.annotations_path = root / ANNOTATIONS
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
        images = files_under(root / IMAGES_DIR)
        masks = files_under(root / MASKS_DIR)
        gts = files_under(root / GT_DIR)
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

        The mask rule of ``everybody.data.masks`` (PNG modes L, P and 1; an all-zero mask counts
        as "parts"). Raises DataError for a wrong size, another mode or labels outside 0..6 that
        do not form a pure 0/255 silhouette.
        """
        i = self._row(i)
        path = self.mask_path(i)
        arr = read_mask(path, f"mask of item {self.stems[i]!r} not found")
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

