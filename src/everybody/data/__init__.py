"""Dataset and fit directories (FORMAT.md): reading, validation, writing, torch access.

>>> from everybody.data import Dataset, DatasetWriter, FitWriter, read_fits, iter_batches
>>> ds = Dataset("DATASET")
>>> for batch in iter_batches(ds, 32):   # stacked tensors: keypoints (B, 17, 3), mask, K, box, ...
...     ...
"""

from __future__ import annotations

from everybody.data.dataset import (
    Dataset,
    DatasetWriter,
    Item,
    TorchDataset,
    check_mask,
    coco_category,
    gt_arrays,
    iter_batches,
    load_batch,
    read_gt,
    write_gt,
)
from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.fits import FitResults, FitWriter, read_fits
from everybody.io_utils import save_npz_atomic

__all__ = [
    "Dataset",
    "DatasetWriter",
    "Item",
    "TorchDataset",
    "iter_batches",
    "load_batch",
    "check_mask",
    "coco_category",
    "gt_arrays",
    "read_gt",
    "write_gt",
    "save_npz_atomic",
    "DataError",
    "DataFileNotFound",
    "FitWriter",
    "FitResults",
    "read_fits",
]
