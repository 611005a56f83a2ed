"""Readers of the paper's datasets: their own on-disk layouts -> FORMAT.md dataset directories.

>>> from everybody.convert import convert, ConvertConfig
>>> report = convert("ssp3d", "ssp_3d", "data/ssp3d", ConvertConfig(smpl_path="smpl/"))

One module per dataset (its docstring names the layout's source: the dataset's README or
official loader); ``common`` holds the options, the report, the checks and the write loop.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from everybody.convert.coco import convert_coco
from everybody.convert.common import REPORT_FILE, ConvertConfig, ConvertError, ConvertReport
from everybody.convert.lsp import convert_lsp
from everybody.convert.pw3d import convert_3dpw
from everybody.convert.spin_npz import convert_h36m, convert_mpii
from everybody.convert.ssp3d import convert_ssp3d

__all__ = ["CONVERTERS", "REPORT_FILE", "ConvertConfig", "ConvertError", "ConvertReport", "convert"]

CONVERTERS: dict[str, Callable[[Path, Path, ConvertConfig | None], ConvertReport]] = {
    "ssp3d": convert_ssp3d,
    "3dpw": convert_3dpw,
    "h36m": convert_h36m,
    "lsp": convert_lsp,
    "mpii": convert_mpii,
    "coco": convert_coco,
}


def convert(
    dataset: str,
    root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: ConvertConfig | None = None,
) -> ConvertReport:
    """Convert ``dataset`` (a key of ``CONVERTERS``) found at ``root`` into a FORMAT.md dataset at
    ``out``; an existing ``out`` is resumed (items already there are kept)."""
    if dataset not in CONVERTERS:
        raise ValueError(f"unknown dataset {dataset!r}: expected one of {', '.join(CONVERTERS)}")
    root_p = Path(root).expanduser()
    if not root_p.is_dir():
        raise ConvertError(str(root_p), None, "dataset folder not found")
    out_p = Path(out).expanduser()
    if out_p.resolve() == root_p.resolve():
        raise ValueError(f"--out {out_p} is the source dataset folder: choose another directory")
    return CONVERTERS[dataset](root_p, out_p, config)
