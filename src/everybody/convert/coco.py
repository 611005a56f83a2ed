"""COCO person keypoints (Lin et al. 2014; the format of cocodataset.org/#format-data, as read by
pycocotools and SPIN's ``datasets/preprocess/coco.py``).

ROOT/annotations/person_keypoints_<split>.json with ``images`` [{id, file_name, width, height}]
and ``annotations`` [{id, image_id, category_id, keypoints (51: x, y, v COCO-17), num_keypoints,
bbox [x, y, w, h], iscrowd}]; images in ROOT/<split>/ (or ROOT/images/<split>/, ROOT/images/).

The JSON is read with the standard library: only the two lists are needed, and pycocotools'
index adds nothing here (the ``test`` extra installs pycocotools to check that converted datasets
load with it). One item per annotation with ``iscrowd`` 0 and enough keypoints (by default SPIN's
rule: all 12 limb joints, shoulders to ankles, labelled), stem ``<image stem>_<annotation id>``;
keypoints and bbox are copied as they are.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from everybody.convert.common import ConvertConfig, ConvertError, ConvertReport, ItemSpec, run_items

LIMBS = slice(5, 17)  # COCO-17 shoulders .. ankles


def find_annotations(root: Path, config: ConvertConfig) -> Path:
    if config.annotations is not None:
        return config.annotations
    found = sorted((root / "annotations").glob("person_keypoints_*.json"))
    if config.split:
        found = [p for p in found if p.stem == f"person_keypoints_{config.split}"]
    if len(found) != 1:
        what = "no" if not found else f"{len(found)}"
        raise ConvertError(
            str(root / "annotations"), None,
            f"{what} person_keypoints_*.json file(s) found: pass --split or --annotations",
        )  # fmt: skip
    return found[0]


def _image_dir(root: Path, split: str | None) -> Path:
    candidates = ([root / split, root / "images" / split] if split else []) + [root / "images", root]
    for d in candidates:
        if d.is_dir():
            return d
    return candidates[0]


def _load(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConvertError(str(path), None, "file not found")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ConvertError(str(path), None, f"invalid JSON ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ConvertError(str(path), None, f"expected a JSON object, got {type(data).__name__}")
    for key in ("images", "annotations"):
        if key not in data:
            raise ConvertError(str(path), key, "missing key")
        if not isinstance(data[key], list):
            raise ConvertError(str(path), key, f"expected a list, got {type(data[key]).__name__}")
    return data


def convert_coco(root: Path, out: Path, config: ConvertConfig | None = None) -> ConvertReport:
    """COCO keypoints at ``root`` -> FORMAT.md dataset at ``out``, one item per kept person."""
    config = config or ConvertConfig()
    root = Path(root)
    path = find_annotations(root, config)
    m = re.fullmatch(r"person_keypoints_(.+)", path.stem)
    split = config.split or (m.group(1) if m else None)
    images_dir = _image_dir(root, split)
    data = _load(path)
    report = ConvertReport("coco", str(root), str(out))
    images: dict[int, dict[str, Any]] = {}
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise ConvertError(str(path), f"images[{i}]", "expected an object with id and file_name")
        images[im["id"]] = im

    def items() -> Iterator[ItemSpec]:
        for j, ann in enumerate(data["annotations"]):
            field = f"annotations[{j}]"
            if not isinstance(ann, dict):
                raise ConvertError(str(path), field, "expected an object")
            for key in ("id", "image_id", "keypoints"):
                if key not in ann:
                    raise ConvertError(str(path), f"{field}.{key}", "missing key")
            if ann.get("category_id", 1) != 1 or ann.get("iscrowd", 0):
                continue
            try:
                kps = np.asarray(ann["keypoints"], np.float64).reshape(17, 3)
            except (TypeError, ValueError):
                raise ConvertError(
                    str(path), f"{field}.keypoints", "expected 51 numbers (17 x, y, v)"
                ) from None
            labelled = kps[:, 2] > 0
            if labelled.sum() < max(config.min_keypoints, 1) or (
                config.coco_limbs_required and not labelled[LIMBS].all()
            ):
                continue
            im = images.get(ann["image_id"])
            if im is None:
                raise ConvertError(str(path), f"{field}.image_id", f"{ann['image_id']!r} is not in images")
            fname = str(im["file_name"])
            stem = f"{Path(fname).stem}_{ann['id']}"
            bbox = ann.get("bbox")
            bb = np.asarray(bbox, np.float64) if isinstance(bbox, list) and len(bbox) == 4 else None
            kps[~labelled] = 0.0
            kps[:, 2] = np.clip(np.round(kps[:, 2]), 0, 2)
            yield ItemSpec(
                stem=stem,
                image=images_dir / fname,
                keypoints=kps,
                bbox=bb,
                extras={
                    "image": {"coco_image_id": im["id"]},
                    "annotation": {"coco_annotation_id": ann["id"]},
                },
            )

    return run_items(items(), Path(out), report, config, None)
