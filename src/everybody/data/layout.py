"""Directory layout of FORMAT.md and its two path rules: the stem of an image, the folder of a fit directory.

Layout::

    DATASET/annotations.json     COCO person keypoints, one annotation per image (required)
    DATASET/images/<file_name>   RGB image (optional)
    DATASET/masks/<stem>.png     part labels 0..6 or silhouette 0/255, image size (optional)
    DATASET/gt/<stem>.npz        ground truth (``everybody.data.records``; optional)
    FITS/fits/<stem>.npz         fits, the same npz schema
    FITS/fits/summary.json       the fits' summary (``everybody.data.fits``)

Stem rule: ``<stem>`` is ``file_name`` without its extension and keeps its subfolders
(``"a/b.png"`` -> ``"a/b"``); a file name is a relative '/'-separated path without ``..``, ``\\``
or empty parts. Fit-directory rule: ``FITS/fits`` if that folder exists, else ``FITS`` itself.
Every reader and writer of the project applies these rules through this module.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from everybody.data.errors import DataError, DataFileNotFound

__all__ = [
    "ANNOTATIONS",
    "IMAGES_DIR",
    "MASKS_DIR",
    "GT_DIR",
    "FITS_DIR",
    "SUMMARY",
    "stem_of",
    "check_stem",
    "resolve_fits_dir",
    "files_under",
    "read_json",
]

ANNOTATIONS = "annotations.json"
IMAGES_DIR = "images"
MASKS_DIR = "masks"
GT_DIR = "gt"
FITS_DIR = "fits"
SUMMARY = "summary.json"


def stem_of(file_name: str) -> str:
    """The stem of an image ``file_name``: without its extension, subfolders kept."""
    return os.path.splitext(file_name)[0]


def check_stem(stem: str, file: str, field: str) -> None:
    """Raise DataError unless ``stem`` (or a file name) is a non-empty relative '/'-separated path
    without ``..``, ``.``, ``\\``, newlines or empty parts."""
    if not isinstance(stem, str) or not stem:
        raise DataError(file, field, f"expected a non-empty string, got {stem!r}")
    parts = stem.split("/")
    if stem.startswith("/") or "\\" in stem or any(p in ("", ".", "..") for p in parts) or "\n" in stem:
        raise DataError(file, field, f"{stem!r} must be a relative path without '..', '\\' or empty parts")


def resolve_fits_dir(fits_dir: str | os.PathLike[str]) -> Path:
    """The folder holding ``<stem>.npz`` and ``summary.json``: ``FITS/fits`` if it is a directory,
    else ``FITS`` itself (whether or not that exists)."""
    p = Path(fits_dir)
    return p / FITS_DIR if (p / FITS_DIR).is_dir() else p


def files_under(d: Path) -> set[str]:
    """Relative paths ('/'-separated) of the files under directory d (empty if it does not exist)."""
    out: set[str] = set()
    if not d.is_dir():
        return out
    for dirpath, _dirs, files in os.walk(d):
        rel = os.path.relpath(dirpath, d)
        prefix = "" if rel == "." else rel.replace(os.sep, "/") + "/"
        out.update(prefix + f for f in files)
    return out


def read_json(path: Path, label: str) -> Any:
    """Load a JSON file; every failure (missing, not a file, bad JSON or UTF-8, too deep) raises
    DataError (DataFileNotFound when missing) naming ``label``."""
    if not path.is_file():
        raise DataFileNotFound(label, None, "file not found" if not path.exists() else "not a file")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(label, None, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except RecursionError:
        raise DataError(label, None, "JSON nested too deeply") from None
    except UnicodeDecodeError as e:
        raise DataError(label, None, f"not UTF-8 text ({e.reason})") from None
