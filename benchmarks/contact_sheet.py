"""Contact sheet of synthetic samples: RGB images with their keypoints, tiled into one PNG.

    .venv/bin/python benchmarks/contact_sheet.py --poses wide --n 160 --per-family 3 --cols 9 \
        --out docs/img/wide_contact_sheet.png
    .venv/bin/python benchmarks/contact_sheet.py --poses standard --n 160 --per-family 6 --cols 10 \
        --out docs/img/standard_contact_sheet.png

Generates ``--n`` items of ``--split`` (or reads an existing dataset with ``--data``) and draws
each image with its annotated COCO-17 keypoints: filled dots for visible ones (v = 2), hollow
dots for occluded ones (v = 1; behind a body part or an occluder), nothing for v = 0 (out of
the image or dropped), bones between labelled pairs, and a caption with the pose family and,
for the wide world, the framing and the number of occluders.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from everybody.data import Dataset
from everybody.synth import SynthConfig, generate
from everybody.synth.poses import FAMILIES
from everybody.synth.poses_wide import WIDE_FAMILIES

# COCO-17 bones (index pairs) and a colour per body side
BONES: tuple[tuple[int, int], ...] = (
    (0, 1), (0, 2), (1, 3), (2, 4), (5, 6), (5, 7), (7, 9), (6, 8), (8, 10),
    (5, 11), (6, 12), (11, 12), (11, 13), (13, 15), (12, 14), (14, 16),
)  # fmt: skip
LEFT = {1, 3, 5, 7, 9, 11, 13, 15}


def _colour(k: int) -> tuple[int, int, int]:
    if k in LEFT:
        return (40, 220, 40)
    if k == 0:
        return (250, 250, 250)
    return (240, 60, 200)


def draw_tile(image: np.ndarray, kp: np.ndarray, caption: str, scale: int = 1) -> Any:
    """One tile: image (H, W, 3) uint8, keypoints (17, 3) pixels + visibility, a caption line."""
    im = Image.fromarray(image).convert("RGB")
    if scale != 1:
        im = im.resize((im.width * scale, im.height * scale), Image.NEAREST)
    d = ImageDraw.Draw(im)
    xy = kp[:, :2] * scale
    v = kp[:, 2]
    for a, b in BONES:
        if v[a] > 0 and v[b] > 0:
            d.line([tuple(xy[a]), tuple(xy[b])], fill=_colour(b), width=max(1, scale))
    r = 2.5 * scale
    for k in range(17):
        if v[k] <= 0:
            continue
        box = [xy[k, 0] - r, xy[k, 1] - r, xy[k, 0] + r, xy[k, 1] + r]
        if v[k] >= 2:
            d.ellipse(box, fill=_colour(k), outline=(0, 0, 0))
        else:
            d.ellipse(box, outline=_colour(k), width=max(1, scale))
    d.rectangle([0, im.height - 12, im.width, im.height], fill=(0, 0, 0))
    d.text((2, im.height - 12), caption, fill=(255, 255, 255))
    return im


def contact_sheet(
    data: Path, out: Path, cols: int = 8, limit: int | None = None, per_family: int = 0
) -> dict[str, int]:
    """Tile the items of dataset ``data`` (images + keypoints) into ``out`` (PNG); returns the
    shown items' family counts. ``per_family`` > 0: the first ``per_family`` items of each pose
    family, grouped by family (in the sampler's family order), instead of the first ``limit``."""
    ds = Dataset(data)
    n = len(ds) if limit is None or per_family > 0 else min(limit, len(ds))
    rows: list[tuple[str, int, str]] = []  # (family, index, caption)
    for i in range(n):
        fam, cap = "", ""
        if ds.has_gt[i]:
            params = ds.load_gt(i)["params"]
            params = params if isinstance(params, dict) else json.loads(params)
            syn = params.get("synth", {})
            fam = cap = syn.get("pose_family", "")
            if syn.get("poses") == "wide":
                cap += f" {syn.get('framing', '')}" + (
                    f" occ{syn['occluders']}" if syn.get("occluders") else ""
                )
        rows.append((fam, i, cap))
    if per_family > 0:
        order: dict[str, int] = {}
        for f in (*WIDE_FAMILIES, *FAMILIES, "fallback", ""):
            order.setdefault(f, len(order))
        picked: dict[str, int] = {}
        keep = []
        for fam, i, cap in rows:
            if picked.get(fam, 0) < per_family:
                picked[fam] = picked.get(fam, 0) + 1
                keep.append((fam, i, cap))
        rows = sorted(keep, key=lambda r: (order.get(r[0], len(order)), r[1]))
    families: dict[str, int] = {}
    tiles = []
    for fam, i, cap in rows:
        families[fam] = families.get(fam, 0) + 1
        tiles.append(draw_tile(ds.load_image(i), np.asarray(ds.item(i).keypoints, dtype=float), cap))
    if not tiles:
        raise ValueError(f"{data}: no items")
    w, h = tiles[0].size
    rows = (len(tiles) + cols - 1) // cols
    sheet = Image.new("RGB", (cols * w, rows * h), (255, 255, 255))
    for k, t in enumerate(tiles):
        sheet.paste(t, ((k % cols) * w, (k // cols) * h))
    out.parent.mkdir(parents=True, exist_ok=True)
    # 256-colour palette without dithering: a few hundred kB instead of megabytes
    sheet.quantize(256, dither=Image.Dither.NONE).save(out, optimize=True)
    return families


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", default="wide", choices=["standard", "wide"])
    ap.add_argument("--split", default="standard", choices=["train", "standard", "obese"])
    ap.add_argument("--n", type=int, default=48, help="items to generate (or to show without --per-family)")
    ap.add_argument("--per-family", type=int, default=0, help="show this many items of each pose family")
    ap.add_argument(
        "--seed", type=int, default=7, help="dataset seed (7: neither a test nor a validation seed)"
    )
    ap.add_argument("--size", type=int, default=160, help="image side in pixels")
    ap.add_argument("--cols", type=int, default=8)
    ap.add_argument("--data", type=Path, default=None, help="an existing dataset to show instead")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    if args.data is not None:
        fams = contact_sheet(args.data, args.out, args.cols, args.n, args.per_family)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SynthConfig(image_size=args.size, batch_size=16, poses=args.poses)
            summary = generate(tmp, split=args.split, n=args.n, seed=args.seed, config=cfg, progress=False)
            fams = contact_sheet(Path(tmp), args.out, args.cols, None, args.per_family)
            print(
                json.dumps({k: summary[k] for k in ("families", "framing", "occluded_items") if k in summary})
            )
    print(f"{args.out}: {sum(fams.values())} items, families {fams}", file=sys.stderr)


if __name__ == "__main__":
    main()
