"""The format layer: dataset and fit directories of FORMAT.md, read, validated, written, as tensors.

>>> from everybody.data import Dataset, DatasetWriter, FitWriter, read_fits, iter_batches
>>> ds = Dataset("DATASET")
>>> for batch in iter_batches(ds, 32):   # stacked tensors: keypoints (B, 17, 3), mask, K, box, ...
...     ...

Modules: ``layout`` (file names, the stem and fit-directory rules), ``annotations``
(annotations.json), ``masks`` (the mask rule), ``records`` (the gt / fit npz schema and its
params), ``dataset`` (the reader), ``batching`` (torch batches), ``writer`` (``DatasetWriter``),
``fits`` (fit directories), ``errors`` (``DataError``).
"""

from __future__ import annotations

from everybody.data.annotations import coco_category
from everybody.data.batching import TorchDataset, iter_batches, load_batch
from everybody.data.dataset import Dataset, Item
from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.fits import FitResults, FitWriter, read_fits
from everybody.data.masks import check_mask
from everybody.data.records import gt_arrays, read_gt, write_gt
from everybody.data.writer import DatasetWriter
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
