"""``generate``: write (or complete) a synthetic split in the FORMAT.md layout.

Per item (stem ``{split}_{index:06d}``): ``masks/<stem>.png`` (six-part labels of the nearest
surface plus boundary noise), ``images/<stem>.png`` (Lambertian RGB), the keypoints, box and K in
``annotations.json``, and (not for ``pool``) ``gt/<stem>.npz`` with the exact ground truth and
the ``params.synth`` metadata; see the ``everybody.synth`` docstring. Items are computed in
whole chunks (``World.chunk``); every file is written atomically and annotations.json after each
chunk, so a rerun into the same directory resumes where an interrupted run stopped.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from tqdm.auto import tqdm

from everybody import body
from everybody.data import DatasetWriter
from everybody.io_utils import atomic_write_json
from everybody.synth.config import FRAMINGS, SPLITS, SynthConfig
from everybody.synth.poses import FAMILIES
from everybody.synth.poses_wide import WIDE_FAMILIES
from everybody.synth.world import World

__all__ = ["META_FILE", "GENERATOR_ID", "generate"]

META_FILE = "synth.json"
# the generator's id in synth.json (a format name kept from the module's first home, not an import path)
GENERATOR_ID = "everybody.data.synth/v1"


def _png_bytes(image: np.ndarray, level: int) -> bytes:
    """A deterministic PNG of an (H, W, 3) uint8 image at zlib ``level``."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", compress_level=level)
    return buf.getvalue()


def _check_meta(root: Path, meta: dict[str, Any]) -> None:
    """Write ``synth.json`` in a new dataset, or check that an existing one matches ``meta``."""
    path = root / META_FILE
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: cannot read the generator record: {e}") from None
        for key in ("generator", "split", "seed", "body_model"):
            if old.get(key) != meta[key]:
                raise ValueError(
                    f"{path}: {key}: this directory was generated with {key}={old.get(key)!r}, "
                    f"not {meta[key]!r}; use another output directory"
                )
        old_cfg = old.get("config") or {}
        diff = sorted(
            k for k in set(old_cfg) | set(meta["config"]) if old_cfg.get(k) != meta["config"].get(k)
        )
        if diff:
            was = ", ".join(f"{k}={old_cfg.get(k)!r}" for k in diff)
            raise ValueError(
                f"{path}: config: this directory was generated with {was}; "
                "use the same settings or another output directory"
            )
    else:
        atomic_write_json(path, meta, indent=1)


def _gt_record(
    model: Any,
    res: dict[str, Any],
    j: int,
    split: str,
    index: int,
    seed: int,
    family: str,
    anthropometry: dict[str, float],
    wide: bool,
) -> dict[str, Any]:
    """The ``gt/<stem>.npz`` record (``DatasetWriter.add(gt=...)``) of row j of a chunk: exact 3D,
    the model parameters with K and the ``synth`` metadata, anthropometry and the extension keys
    (``keypoints2d_clean``; ``occluder_mask`` in the wide world)."""
    params = model.params_to_json(res["pose"][j], res["shape"][j], res["transl"][j])
    params["K"] = res["K"][j].tolist()
    params["synth"] = {
        "split": split,
        "index": index,
        "seed": int(seed),
        "pose_family": family,
        "pose_rounds": int(res["rounds"][j]),
        "view_deg": {
            k: float(x) for k, x in zip(("yaw", "pitch", "roll"), res["view"][j].tolist(), strict=True)
        },
    }
    if wide:
        params["synth"]["poses"] = "wide"
        params["synth"]["framing"] = FRAMINGS[int(res["framing"][j])]
        params["synth"]["occluders"] = int(res["occluders"][j])
    gt = {
        "joints3d": res["joints"][j],
        "vertices": res["vertices"][j],
        "rest_vertices": res["rest_vertices"][j],
        "body_model": model.id,
        "params": params,
        "K": res["K"][j],
        "anthropometry": anthropometry,
        "extra": {"keypoints2d_clean": res["keypoints_clean"][j].float().numpy()},
    }
    if wide:
        gt["extra"]["occluder_mask"] = res["occluder_mask"][j].numpy().astype(np.uint8)
    return gt


def generate(
    out_dir: str | Path,
    split: str = "train",
    n: int = 100,
    seed: int = 0,
    config: SynthConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Generate (or complete) ``n`` items of ``split`` in ``out_dir`` (FORMAT.md layout).

    Returns a summary: split, n, seed, written (items written by this call), skipped (already
    present), seconds, items_per_second, bmi (min/mean/max of the items written), families
    (counts), mean pose rounds, out_dir. Raises ValueError for a bad split/n or a directory made
    with other settings.
    """
    cfg = config or SynthConfig()
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = body.load("anny")
    world: World | None = None  # built on the first chunk that has work to do
    wide = cfg.poses == "wide"
    families = WIDE_FAMILIES if wide else FAMILIES

    meta = {
        "generator": GENERATOR_ID,
        "split": split,
        "seed": int(seed),
        "body_model": model.id,
        "config": cfg.to_json(),
    }
    _check_meta(root, meta)
    writer = DatasetWriter(root)
    done = writer.done_stems()
    S = cfg.image_size
    B = cfg.batch_size
    bar = None
    if progress:
        bar = tqdm(total=n, desc=f"synth {split}", unit="item")
        bar.update(sum(1 for i in range(n) if f"{split}_{i:06d}" in done))
    prev_threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    written, skipped = 0, 0
    bmis: list[float] = []
    fam_counts = dict.fromkeys((*families, "fallback"), 0)
    framing_counts = dict.fromkeys(FRAMINGS, 0)
    occluded_items = 0
    rounds_sum = 0
    try:
        for start in range(0, n, B):
            todo = [i for i in range(start, min(start + B, n)) if f"{split}_{i:06d}" not in done]
            skipped += min(start + B, n) - start - len(todo)
            if not todo:
                continue
            if world is None:
                world = World(cfg)
            res = world.chunk(split, seed, start)
            for i in todo:
                j = i - start
                stem = f"{split}_{i:06d}"
                gt = None
                a = {k: float(v[j]) for k, v in res["anthro"].items()}
                fam = int(res["family"][j])
                fam_name = families[fam] if fam >= 0 else "fallback"
                if split != "pool":
                    gt = _gt_record(model, res, j, split, i, seed, fam_name, a, wide)
                image = None
                if res["image"] is not None:
                    image = _png_bytes(res["image"][j].numpy(), cfg.png_compress_level)
                writer.add(
                    stem,
                    keypoints=res["keypoints"][j].double().numpy(),
                    bbox=res["bbox"][j].numpy(),
                    width=S,
                    height=S,
                    K=res["K"][j].numpy(),
                    image=image,
                    mask=res["mask"][j].numpy(),
                    gt=gt,
                )
                written += 1
                bmis.append(a["bmi"])
                fam_counts[fam_name] += 1
                if wide:
                    framing_counts[FRAMINGS[int(res["framing"][j])]] += 1
                    occluded_items += int(res["occluders"][j] > 0)
                rounds_sum += int(res["rounds"][j])
            writer.flush()
            if bar is not None:
                bar.update(len(todo))
    finally:
        torch.set_num_threads(prev_threads)
        if bar is not None:
            bar.close()
    writer.close()
    secs = time.perf_counter() - t0
    extra: dict[str, Any] = {}
    if wide:
        extra = {"poses": "wide", "framing": framing_counts, "occluded_items": occluded_items}
    return {
        "split": split,
        "n": n,
        "seed": int(seed),
        "written": written,
        "skipped": skipped,
        "seconds": round(secs, 3),
        "items_per_second": round(written / secs, 3) if written else 0.0,
        "bmi": {"min": min(bmis), "mean": sum(bmis) / len(bmis), "max": max(bmis)} if bmis else None,
        "families": fam_counts,
        "pose_rounds_mean": rounds_sum / written if written else 0.0,
        "out_dir": str(root),
        **extra,
    }
