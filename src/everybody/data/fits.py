"""Fit directories (FORMAT.md): ``<dir>/fits/<stem>.npz`` (ground-truth schema) + ``<dir>/fits/summary.json``.

``summary.json`` = ``{"method": str, "settings": {...}, "items": [{"stem", "status": "ok" | "failed"
| "implausible", "error" (failed / implausible only), "seconds", "losses": {...}}]}``, plus the
extensions ``dataset`` (the fitted dataset's resolved path) and per item ``fingerprint`` (a hash of
the item's inputs and the settings; see ``everybody.fit.run``). ``FitWriter`` rewrites it
atomically after every ``flush_every`` results, resumes from an existing one and holds an advisory
lock (``fits/.lock``) so that a second writer of the same directory is refused; ``read_fits``
reads and checks it.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.layout import FITS_DIR, SUMMARY, check_stem, read_json, resolve_fits_dir
from everybody.data.records import gt_arrays, read_gt
from everybody.io_utils import atomic_write_json, json_dumps, save_npz_atomic

__all__ = ["FitWriter", "FitResults", "read_fits", "STATUSES"]

STATUSES = ("ok", "failed", "implausible")
LOCK = ".lock"


def _json_ready(value: Any, file: str, field_name: str) -> Any:
    """JSON-normalised copy (dict keys str, tuples -> lists); raises DataError if not serialisable."""
    try:
        return json.loads(json_dumps(value))
    except (TypeError, ValueError) as e:
        raise DataError(file, field_name, f"not JSON-serialisable: {e}") from None


def _clean_losses(losses: Mapping[str, Any] | None, file: str, stem: str) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k, v in (losses or {}).items():
        if hasattr(v, "item"):
            v = v.item()
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise DataError(file, f"items[{stem!r}].losses.{k}", f"expected a number, got {v!r}")
        out[str(k)] = float(v) if math.isfinite(v) else None  # JSON has no NaN / inf
    return out


class FitWriter:
    """Write fit results of one method to ``out_dir/fits/``, resumably.

    ``write`` validates and saves ``fits/<stem>.npz`` atomically and records an "ok" entry;
    ``fail`` records a "failed" entry (and removes a stale npz of that stem). summary.json is
    rewritten atomically every ``flush_every`` records (but at most once per ``min_interval_s``
    seconds; each rewrite costs O(items), so raise these for very long runs) and on
    ``flush``/``close``/leaving a ``with`` block. Entries not yet flushed when a process dies are
    simply redone on resume. Reopening a directory keeps its entries (``done_stems``); "ok" entries whose
    npz is missing are dropped so the item is redone. A different ``method`` raises DataError, as
    do different ``settings`` unless ``strict_settings=False`` (then the new settings are kept).
    Writing a stem again replaces its entry.

    ``dataset`` (optional) names the fitted dataset: a directory whose summary records another
    dataset raises DataError. While open, the writer holds an exclusive ``fcntl.flock`` on
    ``fits/.lock``; another open writer of the directory (any process) raises DataError.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        method: str,
        settings: Mapping[str, Any] | None = None,
        flush_every: int = 1,
        strict_settings: bool = True,
        min_interval_s: float = 0.0,
        dataset: str | None = None,
    ) -> None:
        if not isinstance(method, str) or not method:
            raise ValueError(f"method: expected a non-empty string, got {method!r}")
        if flush_every < 1:
            raise ValueError(f"flush_every: expected >= 1, got {flush_every}")
        self.out_dir = Path(out_dir)
        self.dir = self.out_dir / FITS_DIR
        self.summary_path = self.dir / SUMMARY
        self._label = str(self.summary_path)
        self.method = method
        self.settings: dict[str, Any] = _json_ready(dict(settings or {}), self._label, "settings")
        self.flush_every = flush_every
        self.min_interval_s = min_interval_s
        self._last_flush = 0.0
        self._items: dict[str, dict[str, Any]] = {}
        self._pending = 0
        self.closed = False
        self.dataset = dataset
        self._lock = None
        self.dir.mkdir(parents=True, exist_ok=True)
        self._resume(method, strict_settings)  # refuse another method / dataset before the lock says "busy"
        self._acquire_lock()
        try:
            self._items.clear()
            self._resume(method, strict_settings)  # again, under the lock
        except BaseException:
            self._release_lock()
            raise

    def _acquire_lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no advisory lock
            return
        fh = open(self.dir / LOCK, "a+")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise DataError(
                str(self.dir / LOCK), None,
                "another process (or writer) is writing this fit directory; wait for it or use another --out",
            ) from None
        self._lock = fh

    def _release_lock(self) -> None:
        if self._lock is not None:
            self._lock.close()  # closing the file releases the flock
            self._lock = None

    def _resume(self, method: str, strict_settings: bool) -> None:
        if self.summary_path.exists():
            old = read_fits(self.out_dir, check_files=False)
            old_ds = old.extra.get("dataset")
            if self.dataset is not None and isinstance(old_ds, str) and old_ds != self.dataset:
                raise DataError(
                    self._label, "dataset",
                    f"directory holds fits of the dataset {old_ds}, not {self.dataset}; "
                    "use another --out (or delete its fits/)",
                )
            if self.dataset is None and isinstance(old_ds, str):
                self.dataset = old_ds
            if old.method != method:
                raise DataError(
                    self._label, "method", f"directory holds fits of {old.method!r}, not {method!r}"
                )
            if old.settings != self.settings and strict_settings:
                raise DataError(
                    self._label,
                    "settings",
                    "differ from the settings of the existing fits "
                    "(use another directory or strict_settings=False)",
                )
            for it in old.items:
                if it["status"] != "failed" and not (self.dir / f"{it['stem']}.npz").is_file():
                    continue
                self._items[it["stem"]] = dict(it)

    def __enter__(self) -> FitWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._items)

    def done_stems(self, include_failed: bool = True) -> set[str]:
        """Stems with a recorded result ("ok" / "implausible", and "failed" unless include_failed=False)."""
        return {s for s, it in self._items.items() if include_failed or it["status"] != "failed"}

    def entry(self, stem: str) -> dict[str, Any] | None:
        """The recorded summary entry of a stem (a copy), or None."""
        it = self._items.get(stem)
        return None if it is None else dict(it)

    def npz_path(self, stem: str) -> Path:
        return self.dir / f"{stem}.npz"

    def write(
        self,
        stem: str,
        joints3d: Any,
        vertices: Any,
        rest_vertices: Any,
        body_model: str,
        params: Mapping[str, Any] | str,
        K: Any,
        anthropometry: Mapping[str, Any] | str | None = None,
        *,
        seconds: float,
        losses: Mapping[str, Any] | None = None,
        extra: Mapping[str, Any] | None = None,
        fingerprint: str | None = None,
        implausible: str | None = None,
    ) -> Path:
        """Save one fit (arrays numpy or torch, metres, camera frame; see ``write_gt``). With
        ``implausible`` (the reason) the npz is written but the entry's status is "implausible"."""
        self._check_open()
        check_stem(stem, self._label, "stem")
        path = self.npz_path(stem)
        arrays = gt_arrays(
            joints3d, vertices, rest_vertices, body_model, params, K, anthropometry, extra, file=str(path)
        )
        entry: dict[str, Any] = {
            "stem": stem,
            "status": "ok",
            "seconds": float(seconds),
            "losses": _clean_losses(losses, self._label, stem),
        }
        if implausible:
            entry["status"] = "implausible"
            entry["error"] = " ".join(str(implausible).split())
        if fingerprint is not None:
            entry["fingerprint"] = str(fingerprint)
        save_npz_atomic(path, arrays)
        self._record(entry)
        return path

    def fail(
        self, stem: str, error: str | BaseException, seconds: float = 0.0, fingerprint: str | None = None
    ) -> None:
        """Record a failed item with a one-line error (an exception becomes "Type: message")."""
        self._check_open()
        check_stem(stem, self._label, "stem")
        msg = f"{type(error).__name__}: {error}" if isinstance(error, BaseException) else str(error)
        msg = " ".join(msg.split()) or "unknown error"
        self.npz_path(stem).unlink(missing_ok=True)
        entry: dict[str, Any] = {"stem": stem, "status": "failed", "error": msg, "seconds": float(seconds), "losses": {}}
        if fingerprint is not None:
            entry["fingerprint"] = str(fingerprint)
        self._record(entry)

    def note(self, stem: str, **fields: Any) -> None:
        """Add JSON fields to a recorded entry (e.g. ``viz_error``); written with the next flush."""
        self._check_open()
        if stem in self._items:
            self._items[stem].update(_json_ready(fields, self._label, f"items[{stem!r}]"))
            self._pending += 1

    def _check_open(self) -> None:
        if self.closed:
            raise DataError(self._label, None, "writer is closed")

    def _record(self, entry: dict[str, Any]) -> None:
        if not math.isfinite(entry["seconds"]):
            entry["seconds"] = None
        self._items[entry["stem"]] = entry
        self._pending += 1
        if self._pending >= self.flush_every and time.monotonic() - self._last_flush >= self.min_interval_s:
            self.flush()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"method": self.method, "settings": self.settings}
        if self.dataset is not None:
            out["dataset"] = self.dataset
        out["items"] = list(self._items.values())
        return out

    def flush(self) -> None:
        """Rewrite summary.json atomically."""
        atomic_write_json(self.summary_path, self.to_json(), indent=1)
        self._pending = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self.closed:
            try:
                self.flush()
            finally:
                self.closed = True
                self._release_lock()


@dataclass
class FitResults:
    """A read fit directory: ``method``, ``settings``, ``items`` (summary entries, in order)."""

    dir: Path
    method: str
    settings: dict[str, Any]
    items: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)  # top-level keys beyond method/settings/items

    def __len__(self) -> int:
        return len(self.items)

    @property
    def stems(self) -> list[str]:
        return [it["stem"] for it in self.items]

    @property
    def ok_stems(self) -> list[str]:
        return [it["stem"] for it in self.items if it["status"] == "ok"]

    @property
    def failed(self) -> dict[str, str]:
        """stem -> error message of failed items."""
        return {it["stem"]: it.get("error", "") for it in self.items if it["status"] == "failed"}

    @property
    def implausible(self) -> dict[str, str]:
        """stem -> reason of items whose fit failed a plausibility check (npz written, not "ok")."""
        return {it["stem"]: it.get("error", "") for it in self.items if it["status"] == "implausible"}

    def status(self, stem: str) -> str | None:
        for it in self.items:
            if it["stem"] == stem:
                return it["status"]
        return None

    def path(self, stem: str) -> Path:
        return self.dir / f"{stem}.npz"

    def load(self, stem: str) -> dict[str, Any]:
        """Validated npz content of an item (see ``read_gt``)."""
        return read_gt(self.path(stem))

    def iter_ok(self) -> Iterator[tuple[str, dict[str, Any]]]:
        for stem in self.ok_stems:
            yield stem, self.load(stem)


def read_fits(path: str | os.PathLike[str], check_files: bool = True) -> FitResults:
    """Read a fit directory: the directory holding ``fits/`` or the folder of the npz files itself
    (``everybody.data.layout.resolve_fits_dir``).

    Validates summary.json (``method`` str, ``items[].stem`` unique str, ``items[].status`` "ok",
    "failed" or "implausible"); with check_files, every "ok" item's npz must exist.
    """
    d = resolve_fits_dir(path)
    spath = d / SUMMARY
    label = str(spath)
    if not spath.exists():
        raise DataFileNotFound(label, None, "fit summary not found")
    obj = read_json(spath, label)
    if not isinstance(obj, dict):
        raise DataError(label, None, f"expected a JSON object, got {type(obj).__name__}")
    for key in ("method", "items"):
        if key not in obj:
            raise DataError(label, key, "missing")
    if not isinstance(obj["method"], str):
        raise DataError(label, "method", f"expected a string, got {obj['method']!r}")
    settings = obj.get("settings", {})
    if not isinstance(settings, dict):
        raise DataError(label, "settings", f"expected an object, got {type(settings).__name__}")
    if not isinstance(obj["items"], list):
        raise DataError(label, "items", f"expected a list, got {type(obj['items']).__name__}")
    seen: set[str] = set()
    items: list[dict[str, Any]] = []
    for i, it in enumerate(obj["items"]):
        f = f"items[{i}]"
        if not isinstance(it, dict):
            raise DataError(label, f, f"expected an object, got {type(it).__name__}")
        for key in ("stem", "status"):
            if key not in it:
                raise DataError(label, f"{f}.{key}", "missing")
        stem = it["stem"]
        check_stem(stem, label, f"{f}.stem")
        if stem in seen:
            raise DataError(label, f"{f}.stem", f"duplicate stem {stem!r}")
        seen.add(stem)
        if it["status"] not in STATUSES:
            raise DataError(label, f"{f}.status", f"expected 'ok' or 'failed' or 'implausible', got {it['status']!r}")
        if check_files and it["status"] == "ok" and not (d / f"{stem}.npz").is_file():
            raise DataFileNotFound(
                str(d / f"{stem}.npz"), None, f"{SUMMARY} {f} has status ok but the npz is missing"
            )
        items.append(it)
    extra = {k: v for k, v in obj.items() if k not in ("method", "settings", "items")}
    return FitResults(dir=d, method=obj["method"], settings=settings, items=items, extra=extra)
