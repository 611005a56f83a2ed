"""Mesh labels for 2D-only data: fit a pool with OMR, then write a dataset whose gt/ are the fits.

The result is an ordinary dataset directory (FORMAT.md): annotations.json, masks/ and images/
are copied from the pool, ``gt/<stem>.npz`` are the successful fits (failed items are left
out of the labelled set and listed in ``labels.json``). ``everybody train --data train,LABELED``
then retrains a regressor on the biased set plus the pseudo-labels (the paper's Tables 4-5).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from everybody.fit.run import FitConfig, fit_dataset


def labeled_dataset(pool_dir: str | Path, fits_dir: str | Path, out_dir: str | Path) -> dict:
    """Combine a 2D-only dataset and its fits into a dataset with gt/; returns a summary."""
    from everybody.data import Dataset, DatasetWriter, read_fits

    pool = Dataset(pool_dir)
    fits = read_fits(fits_dir)
    ok = set(fits.ok_stems)
    out = Path(out_dir)
    writer = DatasetWriter(out)
    already = writer.done_stems()
    kept, dropped, errors = [], [], {}
    not_ok = {it["stem"]: it.get("error", it["status"]) for it in fits.items if it["status"] != "ok"}
    try:
        for i in range(len(pool)):
            item = pool.item(i)
            if item.stem not in ok:
                dropped.append(item.stem)
                errors[item.stem] = not_ok.get(item.stem, "not fitted")
                continue
            if item.stem in already:
                kept.append(item.stem)
                continue
            try:  # one unreadable file drops its item, not the labelled set
                mask = pool.load_mask(i)[0] if item.has_mask else None
                image = pool.image_path(i).read_bytes() if item.has_image else None
                writer.add(item.stem, item.keypoints, item.bbox, item.width, item.height, K=item.K, image=image,
                           mask=mask)  # fmt: skip
                gt_path = out / "gt" / f"{item.stem}.npz"
                gt_path.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(fits.path(item.stem), gt_path)
            except (ValueError, OSError) as e:
                writer.remove(item.stem)
                dropped.append(item.stem)
                errors[item.stem] = " ".join(f"{type(e).__name__}: {e}".split())
                continue
            kept.append(item.stem)
    finally:
        writer.close()
    summary = {"pool": str(pool_dir), "fits": str(fits_dir), "method": fits.method, "labeled": len(kept),
               "dropped": dropped, "errors": errors}  # fmt: skip
    from everybody.io_utils import atomic_write_json

    atomic_write_json(out / "labels.json", summary)
    return summary


def label_pool(pool_dir: str | Path, out_dir: str | Path, cfg: FitConfig | None = None, **fit_kwargs) -> dict:
    """Fit ``pool_dir`` (OMR by default) into ``out_dir/fits`` and write ``out_dir/dataset``.

    Items whose fit failed or is implausible are dropped (listed in ``dropped``, with the reason in
    ``errors``). ``out_dir`` must not be, or lie inside, the pool (its outputs would overwrite inputs)."""
    out = Path(out_dir)
    rp, ro = Path(pool_dir).resolve(), out.resolve()
    if ro == rp or rp in ro.parents:
        raise ValueError(f"--out {out_dir}: lies inside the pool {pool_dir}; write the labels elsewhere")
    fit_dataset(pool_dir, out / "fits", cfg or FitConfig(), **fit_kwargs)
    return labeled_dataset(pool_dir, out / "fits", out / "dataset")


__all__ = ["labeled_dataset", "label_pool"]
