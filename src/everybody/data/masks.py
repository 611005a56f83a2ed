"""The mask rule of FORMAT.md: ``masks/<stem>.png`` is a one-channel label map of the image's size.

Accepted PNG modes: "L" (8-bit grey), "P" (palette indices are the labels) and "1" (bilevel,
read as 0/255). Labels: 0 background, 1..6 the six LSP parts ("parts"), or only 0 and 255
("silhouette"); an all-zero mask counts as "parts". Anything else raises DataError.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from everybody.body.parts import NUM_PARTS, SILHOUETTE
from everybody.data.errors import DataError, DataFileNotFound

__all__ = ["MAX_LABEL", "MaskKind", "check_mask", "read_mask"]

MAX_LABEL = NUM_PARTS  # part labels 1..6, 0 background; silhouettes are 0 / SILHOUETTE (255)

MaskKind = Literal["parts", "silhouette"]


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


def read_mask(path: Path, missing: str = "mask not found") -> np.ndarray:
    """uint8 (H, W) labels of a mask PNG of mode L, P or 1 (no size or label check: see
    ``check_mask`` and ``Dataset.load_mask``); DataFileNotFound with ``missing`` when absent."""
    if not path.is_file():
        raise DataFileNotFound(str(path), None, missing)
    try:
        with Image.open(path) as img:
            if img.mode == "1":
                return np.asarray(img.convert("L"))
            if img.mode in ("L", "P"):
                return np.asarray(img)  # "P": palette indices are the labels
            raise DataError(str(path), None, f"expected an 8-bit one-channel PNG (mode L), got mode {img.mode}")
    except OSError as e:
        raise DataError(str(path), None, f"cannot read mask: {e}") from None
