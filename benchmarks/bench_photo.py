"""Accuracy of the photo path on synthetic renders with exact ground truth; prints JSON.

For each split: ``everybody detect`` runs on the RGB renders (the annotations are not used),
then the detections are scored against the ground truth, and OMR + L_shape (the default fit)
is run twice, from the detected annotations and from the ground-truth annotations, and both
fits are evaluated against the ground truth.

* recall: gt people with a detection whose box overlaps theirs (IoU >= 0.5);
* PCK@0.1: detected keypoints within 0.1 x the gt box's longer side of the gt keypoint, over
  the gt's labelled keypoints (a keypoint the detector left unlabelled counts as a miss);
* keypoint error: median pixel distance over keypoints labelled in both;
* silhouette IoU of the detected mask against the gt part mask's foreground;
* PVE-T-SC, PA-MPJPE, PVE-T (mm) of the two fits (both with the gt camera, so only the
  annotations differ), and the ratio detected / gt of PVE-T-SC (target <= 1.25).

    python benchmarks/bench_photo.py --split standard --seed 204 --n 100   # validation seeds
    python benchmarks/bench_photo.py --parts keypoints,net ...             # two part-mask modes

Output: ``detection`` (the scores above), ``gt_parts`` / ``gt_silhouette`` (fits from the gt
keypoints with the true parts / the true silhouette), ``detected-<parts>`` per ``--parts`` mode,
and the PVE-T-SC ratios ``pve_t_sc_ratio_detected-<parts>_vs_gt_{parts,silhouette}``.
(Results written before session 9 name a single mode's keys ``detected`` and
``pve_t_sc_ratio_detected_vs_gt_*``.)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def detection_dataset(gt_dir: Path, det_dir: Path, out: Path, parts: str) -> dict:
    """A dataset with the gt's stems and cameras, the detected keypoints/boxes/masks, and gt/ (for
    eval); returns the detection scores. Items with no matching detection are left out (they count
    as failures in eval)."""
    from everybody.data import Dataset, DatasetWriter
    from everybody.detect import Person, box_iou
    from everybody.photos import mask_of

    gt = Dataset(gt_dir)
    det = Dataset(det_dir)
    by_source: dict[str, list[int]] = {}
    for i in range(len(det)):
        src = Path(det.extras(i)["image"]["source"]).name
        by_source.setdefault(src, []).append(i)
    if out.exists():
        shutil.rmtree(out)
    found, pck_hits, pck_total, kp_err, sil_iou = 0, 0, 0, [], []
    with DatasetWriter(out) as w:
        for i in range(len(gt)):
            item = gt.item(i)
            cands = by_source.get(Path(item.file_name).name, [])
            best, best_iou = None, 0.0
            for j in cands:
                iou = box_iou(det.bboxes[j], item.bbox)
                if iou > best_iou:
                    best, best_iou = j, iou
            if best is None or best_iou < 0.5:
                continue
            found += 1
            kd, kg = det.keypoints[best], item.keypoints
            lab = kg[:, 2] > 0
            both = lab & (kd[:, 2] > 0)
            d = np.linalg.norm(kd[:, :2] - kg[:, :2], axis=-1)
            thr = 0.1 * max(item.bbox[2], item.bbox[3])
            pck_hits += int((both & (d <= thr)).sum())
            pck_total += int(lab.sum())
            kp_err += d[both].tolist()
            gmask = gt.load_mask(i)[0] > 0
            dmask = det.load_mask(best)[0] > 0
            sil_iou.append(float((gmask & dmask).sum() / max((gmask | dmask).sum(), 1)))
            mask = mask_of(Person(keypoints=kd, scores=np.ones(17), mask=dmask, bbox=det.bboxes[best], score=1.0), parts,
                           rgb=gt.load_image(i))  # fmt: skip
            w.add(item.stem, kd, det.bboxes[best], item.width, item.height, K=item.K,
                  image=(gt_dir / "images" / item.file_name).read_bytes(), mask=mask, file_name=item.file_name,
                  extras={"annotation": det.extras(best)["annotation"]})  # fmt: skip
            (out / "gt").mkdir(exist_ok=True)
            shutil.copy(gt.gt_path(i), out / "gt" / (item.stem + ".npz"))
    n = len(gt)
    return {
        "n": n,
        "recall": found / n,
        "pck_0.1": pck_hits / max(pck_total, 1),
        "keypoint_error_px_median": float(np.median(kp_err)) if kp_err else None,
        "silhouette_iou_mean": float(np.mean(sil_iou)) if sil_iou else None,
    }


def silhouette_dataset(gt_dir: Path, out: Path) -> Path:
    """The gt annotations with the part masks merged into silhouettes (the photo path's default mask)."""
    from everybody.data import Dataset, DatasetWriter

    gt = Dataset(gt_dir)
    if out.exists():
        shutil.rmtree(out)
    with DatasetWriter(out) as w:
        for i in range(len(gt)):
            it = gt.item(i)
            w.add(it.stem, it.keypoints, it.bbox, it.width, it.height, K=it.K, mask=gt.load_mask(i)[0] > 0,
                  image=(gt_dir / "images" / it.file_name).read_bytes(), file_name=it.file_name)  # fmt: skip
            (out / "gt").mkdir(exist_ok=True)
            shutil.copy(gt.gt_path(i), out / "gt" / (it.stem + ".npz"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="standard")
    ap.add_argument("--seed", type=int, default=204)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--parts", default="auto", help="comma-separated part-mask modes (auto, silhouette, keypoints, "
                    "net), each fitted from the same detections")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--work", type=Path, default=None, help="working directory (default: the cache)")
    ap.add_argument("--no-fit", action="store_true", help="detection scores only")
    ap.add_argument("--refit-gt", action="store_true", help="redo the fits from the gt annotations too")
    ap.add_argument("--detected-only", action="store_true", help="fit the detections only (no ratios)")
    args = ap.parse_args()
    parts = [p for p in args.parts.split(",") if p]
    bad = sorted(set(parts) - {"auto", "silhouette", "keypoints", "net"})
    if bad or not parts:
        raise SystemExit(f"--parts {args.parts}: expected auto, silhouette, keypoints or net (comma-separated)")

    from everybody.benchmark import dataset_dir
    from everybody.evaluate import evaluate
    from everybody.fit import FitConfig, fit_dataset
    from everybody.photos import detect_photos

    gt_dir = dataset_dir(args.split, args.n, args.seed)
    work = args.work or gt_dir.parent / f"photo-{args.split}-n{args.n}-s{args.seed}"
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    det_dir = work / "detected-raw"
    if det_dir.exists():
        shutil.rmtree(det_dir)
    detect_photos([gt_dir / "images"], det_dir, progress=False)
    t_detect = time.perf_counter() - t0
    res: dict = {"split": args.split, "seed": args.seed, "parts": parts, "detect_seconds": round(t_detect, 1)}
    for p in parts:  # the detection scores do not depend on the part masks: the last run's are kept
        res["detection"] = detection_dataset(gt_dir, det_dir, work / f"detected-{p}", p)
    if not args.no_fit:
        variants = {} if args.detected_only else {"gt_parts": gt_dir,
                                                  "gt_silhouette": silhouette_dataset(gt_dir, work / "gt-silhouette")}
        variants |= {f"detected-{p}": work / f"detected-{p}" for p in parts}
        for name, data in variants.items():
            fits = work / f"fits-{name}"
            reuse = not name.startswith("detected") and not args.refit_gt and (fits / "fits" / "summary.json").exists()
            if not reuse:  # the fits from gt annotations are kept from an earlier run unless --refit-gt
                shutil.rmtree(fits, ignore_errors=True)
                fit_dataset(data, fits, FitConfig(), batch_size=args.batch, progress=False)
            ev = evaluate(fits, gt_dir, progress=False)
            res[name] = {k: ev["mean"].get(k) for k in ("pve_t_sc", "pa_mpjpe", "pve_t", "mpjpe", "miou")}
            res[name]["n"] = ev["n"]
            res[name]["failures"] = len(ev["failures"])
        g, g2 = (res.get(k, {}).get("pve_t_sc") for k in ("gt_silhouette", "gt_parts"))
        for p in parts:
            d = res[f"detected-{p}"]["pve_t_sc"]
            res[f"pve_t_sc_ratio_detected-{p}_vs_gt_silhouette"] = d / g if g and d else None
            res[f"pve_t_sc_ratio_detected-{p}_vs_gt_parts"] = d / g2 if g2 and d else None
    json.dump(res, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
