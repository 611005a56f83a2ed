"""``labels.json`` of a labelled dataset (written by ``everybody label``; see ``everybody.fit.labels``)
and the ``everybody train --max-label-loss RULE`` filter that reads it.

RULE ``X`` keeps the labels with ``label_loss <= X``; ``pNN`` keeps those at or below the NN-th
percentile of ``label_loss`` among the labels of their own dataset (``p90`` drops the worst tenth).
Items of a dataset without labels.json are all kept. Items without a finite label_loss are dropped.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from everybody.data.errors import DataError
from everybody.data.layout import read_json

__all__ = ["LABELS", "parse_label_rule", "read_label_losses", "keep_labels", "filter_label_items"]

LABELS = "labels.json"


def parse_label_rule(rule: float | str) -> tuple[str, float]:
    """``X`` (a number >= 0) -> ("max", X); ``"pNN"`` (0 < NN <= 100) -> ("percentile", NN);
    ValueError naming the option otherwise."""
    if isinstance(rule, (int, float)) and not isinstance(rule, bool):
        v, kind = float(rule), "max"
    else:
        text = str(rule).strip().lower()
        kind = "percentile" if text.startswith("p") else "max"
        try:
            v = float(text[1:] if kind == "percentile" else text)
        except ValueError:
            v = float("nan")
    if kind == "max" and not (math.isfinite(v) and v >= 0):
        raise ValueError(f"--max-label-loss {rule!r}: expected a label loss >= 0, or pNN for a percentile (e.g. p90)")
    if kind == "percentile" and not (math.isfinite(v) and 0 < v <= 100):
        raise ValueError(f"--max-label-loss {rule!r}: expected a percentile p1 to p100 (e.g. p90)")
    return kind, v


def read_label_losses(dataset_dir: str | Path) -> dict[str, float | None] | None:
    """stem -> label_loss from ``DATASET/labels.json`` (None for a dataset without one); raises
    DataError naming the file and field when it is malformed or predates the per-item losses."""
    path = Path(dataset_dir) / LABELS
    if not path.is_file():
        return None
    obj = read_json(path, str(path))
    if not isinstance(obj, dict) or not isinstance(obj.get("items"), list):
        raise DataError(str(path), "items", "missing (made by an older everybody label: rerun it to record the losses)")
    out: dict[str, float | None] = {}
    for k, it in enumerate(obj["items"]):
        if not isinstance(it, dict) or not isinstance(it.get("stem"), str):
            raise DataError(str(path), f"items[{k}].stem", "expected an object with a string stem")
        v = it.get("label_loss")
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise DataError(str(path), f"items[{k}].label_loss", f"expected a number or null, got {v!r}")
        out[it["stem"]] = None if v is None else float(v)
    return out


def keep_labels(dataset_dir: str | Path, stems: list[str], rule: float | str) -> np.ndarray | None:
    """Boolean mask over ``stems`` of the labels that ``rule`` keeps (module notes), or None when
    the dataset has no labels.json. Items without a finite label_loss are dropped."""
    kind, v = parse_label_rule(rule)
    losses = read_label_losses(dataset_dir)
    if losses is None:
        return None
    vals = np.array([np.nan if losses.get(s) is None else losses[s] for s in stems], dtype=np.float64)
    finite = np.isfinite(vals)
    if kind == "max":
        limit = v
    else:
        limit = float(np.percentile(vals[finite], v)) if finite.any() else -np.inf
    return finite & (np.nan_to_num(vals, nan=np.inf) <= limit)


def filter_label_items(parts: list[dict[str, Any]], dirs: list[str] | tuple[str, ...], rule: float | str,
                       quiet: bool = False) -> list[dict[str, Any]]:  # fmt: skip
    """Drop the items of labelled datasets that ``rule`` rejects from preloaded training parts
    (dicts of per-item tensors / arrays plus ``sources``: (dir, stem) pairs, one per item).
    ValueError when no dataset in ``dirs`` has a labels.json. Prints one line per dataset trimmed."""
    parse_label_rule(rule)
    out, labelled = [], 0
    for part, d in zip(parts, dirs, strict=True):
        stems = [s for _, s in part["sources"]]
        keep = keep_labels(d, stems, rule)
        if keep is None:
            out.append(part)
            continue
        labelled += 1
        idx = np.nonzero(keep)[0]
        new: dict[str, Any] = {}
        for k, val in part.items():
            if k == "sources":
                new[k] = [val[j] for j in idx]
            else:
                new[k] = val[idx] if isinstance(val, np.ndarray) else val[torch.as_tensor(idx, dtype=torch.long)]
        if not quiet:
            print(f"{d}: {len(idx)} of {len(stems)} labels kept (--max-label-loss {rule})", file=sys.stderr)
        out.append(new)
    if labelled == 0:
        raise ValueError(f"--max-label-loss {rule}: none of {', '.join(map(str, dirs))} has a {LABELS} "
                         "(made by everybody label)")  # fmt: skip
    return out
