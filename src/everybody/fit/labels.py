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
    kept, dropped = [], []
    for i in range(len(pool)):
        item = pool.item(i)
        if item.stem not in ok:
            dropped.append(item.stem)
            continue
        if item.stem in already:
            kept.append(item.stem)
            continue
        mask = pool.load_mask(i)[0] if item.has_mask else None
        image = pool.image_path(i).read_bytes() if item.has_image else None
        writer.add(item.stem, item.keypoints, item.bbox, item.width, item.height, K=item.K, image=image, mask=mask)
        (out / "gt").mkdir(exist_ok=True)
        shutil.copyfile(fits.path(item.stem), out / "gt" / f"{item.stem}.npz")
        kept.append(item.stem)
    writer.close()
    summary = {"pool": str(pool_dir), "fits": str(fits_dir), "method": fits.method, "labeled": len(kept),
               "dropped": dropped}  # fmt: skip
    from everybody.io_utils import atomic_write_json

    atomic_write_json(out / "labels.json", summary)
    return summary


def label_pool(pool_dir: str | Path, out_dir: str | Path, cfg: FitConfig | None = None, **fit_kwargs) -> dict:
    """Fit ``pool_dir`` (OMR by default) into ``out_dir/fits`` and write ``out_dir/dataset``."""
    out = Path(out_dir)
    fit_dataset(pool_dir, out / "fits", cfg or FitConfig(), **fit_kwargs)
    return labeled_dataset(pool_dir, out / "fits", out / "dataset")


__all__ = ["labeled_dataset", "label_pool"]
