"""Photos in, a FORMAT.md dataset out: ``everybody detect IMAGES... --out DATASET``.

Each photo is read robustly (``everybody.data.photo.read_photo``: EXIF rotation applied, any
colour mode, large photos downscaled to ``max_side`` while decoding), every person in it is
found (``everybody.detect``), and each person becomes one dataset item (FORMAT.md has one
person per image), stem ``<photo stem>_p<k>`` with k = 1, 2, ... by decreasing box size:

* ``images/<stem>.jpg``: the photo as read (people of one photo share the pixels, as hard links
  where the file system allows);
* ``masks/<stem>.png``: where the torso is seen, both shoulders and both hips (``parts="auto"``,
  the default), six parts inside the person's silhouette by the learned segmenter
  (``everybody.parts_net``), or by the keypoint rule (``everybody.data.parts_from_keypoints``)
  where the segmenter's map disagrees with the rule's; else the silhouette (255).
  ``parts="net"`` / ``"keypoints"`` / ``"silhouette"`` force one;
* annotations.json: COCO-17 keypoints with v from BlazePose's visibilities, the bbox, and the
  camera: ``--focal`` (pixels of the original photo) if given, else the EXIF focal length,
  else f = max(W, H) pixels (about 53 degrees across the longer side, as
  ``regressor.default_intrinsics``), principal point at the centre.
  Extensions (README): ``images[].source`` (the photo's path), ``images[].camera_source``
  ("--focal" | "exif" | "default"), ``images[].photo_scale`` (dataset pixels per original
  pixel), ``annotations[].keypoint_scores`` (17 visibilities), ``annotations[].score``,
  ``annotations[].parts_source`` ("net" | "keypoints" | "silhouette") and, where the segmenter
  ran, ``annotations[].parts_agreement``.
* ``photos.json``: one record per photo (source, status "ok" | "no_person" | "failed", error,
  the stems of its people). A photo is identified by its path, size and modification time and
  the settings (``PhotoConfig``), so a rerun skips photos already done and redoes changed ones
  (or all, with other settings); records and annotations.json are
  rewritten atomically every ``flush_every`` photos, so a killed run loses at most those.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image
from tqdm import tqdm

from everybody.data import DatasetWriter
from everybody.data.layout import IMAGES_DIR
from everybody.data.parts_from_keypoints import parts_from_keypoints
from everybody.data.photo import PhotoError, collect_photos, read_photo
from everybody.detect import DetectConfig, Person, PersonDetector
from everybody.io_utils import atomic_write_json
from everybody.parts_net import DEFAULT_WEIGHTS

__all__ = ["PhotoConfig", "PersonMask", "detect_photos", "masks_of", "mask_of", "PHOTOS_LOG", "person_stem"]

PHOTOS_LOG = "photos.json"
PartsMode = Literal["auto", "silhouette", "keypoints", "net"]
# "auto" gives six parts where the torso is seen (both shoulders and both hips labelled): the
# segmenter's, checked against the keypoint rule's (``masks_of``); else it keeps the silhouette:
# without hips (a portrait cut at the waist) the torso / arm split would be guesswork. On the
# validation renders the segmenter's parts beat the rule's, which beat the silhouette
# (docs/photos.md, "Part masks from a photo").
_TORSO_JOINTS = (5, 6, 11, 12)
AUTO_PARTS = "net"  # what "auto" uses where the torso is seen


@dataclass(frozen=True)
class PhotoConfig:
    """Settings of ``detect_photos``."""

    detect: DetectConfig = field(default_factory=DetectConfig)
    max_side: int = 2048  # longest side of the stored (and detected) image, pixels
    focal_px: float | None = None  # focal length in pixels of the original photo (overrides EXIF)
    parts: PartsMode = "auto"  # mask written per person (see PartsMode)
    jpeg_quality: int = 95
    flush_every: int = 16


def person_stem(photo_stem: str, k: int) -> str:
    """Stem of the k-th person (1-based) of a photo."""
    return f"{photo_stem}_p{k}"


def _settings_hash(cfg: PhotoConfig) -> str:
    """8 hex digits of the settings that change what is written for a photo (with the segmenter's
    weights where it may run)."""
    d = asdict(cfg)
    d.pop("flush_every", None)
    if cfg.parts in ("auto", "net"):
        d["auto_parts"] = AUTO_PARTS
        w = DEFAULT_WEIGHTS
        d["segmenter"] = hashlib.sha1(w.read_bytes()).hexdigest()[:12] if w.is_file() else None
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _photo_key(path: Path, settings: str) -> str:
    """A photo's identity: its path, size, modification time and the detection settings."""
    st = path.stat()
    return f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{settings}"


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue()


def _camera(photo: Any, cfg: PhotoConfig) -> tuple[np.ndarray, str]:
    H, W = photo.rgb.shape[:2]
    if cfg.focal_px is not None:
        f, src = float(cfg.focal_px) * photo.scale, "--focal"
    elif photo.focal_px is not None:
        f, src = float(photo.focal_px), "exif"
    else:
        f, src = float(max(W, H)), "default"
    K = np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])
    return K, src


@dataclass(frozen=True)
class PersonMask:
    """The mask written for one person: ``mask`` (H, W) bool silhouette or uint8 six-part labels;
    ``source``: "silhouette", "keypoints" or "net"; ``agreement``: the segmenter's mean part IoU
    with the keypoint rule's map (None where the segmenter did not run)."""

    mask: np.ndarray
    source: str
    agreement: float | None = None


def masks_of(rgb: np.ndarray, people: Sequence[Person], mode: PartsMode) -> list[PersonMask]:
    """The masks of the people of one photo (rgb (H, W, 3) uint8), by ``mode`` (module docstring).

    The segmenter runs once on all the photo's people; a map of it that agrees with the keypoint
    rule's map at a mean part IoU below ``parts_net.model.MIN_AGREEMENT`` is replaced by the rule's.
    """
    modes = [_resolve(p, mode) for p in people]
    out: list[PersonMask | None] = [None] * len(people)
    for k, (p, m) in enumerate(zip(people, modes, strict=True)):
        if m == "silhouette":
            out[k] = PersonMask(p.mask, "silhouette")
        else:
            out[k] = PersonMask(parts_from_keypoints(p.mask, p.keypoints), "keypoints")
    net_people = [k for k, m in enumerate(modes) if m == "net"]
    if net_people:
        from everybody.parts_net.model import (  # on use: torch
            MIN_AGREEMENT,
            agreement,
            load_default,
            segment_people,
        )

        maps = segment_people(load_default(), rgb, [(people[k].mask, people[k].keypoints, people[k].bbox) for k in net_people])
        for k, m in zip(net_people, maps, strict=True):
            rule = out[k].mask  # type: ignore[union-attr]
            a = agreement(m, rule)
            score = round(a, 4) if np.isfinite(a) else None
            out[k] = PersonMask(m, "net", score) if score is not None and a >= MIN_AGREEMENT else PersonMask(rule, "keypoints", score)
    return out  # type: ignore[return-value]


def mask_of(person: Person, mode: PartsMode, rgb: np.ndarray | None = None) -> np.ndarray:
    """The mask of ``masks_of`` for one person (``rgb`` is needed by the "net" mode only)."""
    if _resolve(person, mode) == "net" and rgb is None:
        raise ValueError("parts 'net': the segmenter needs the photo's RGB")
    return masks_of(rgb if rgb is not None else np.zeros((*person.mask.shape, 3), np.uint8), [person], mode)[0].mask


def _resolve(person: Person, mode: PartsMode) -> str:
    if mode == "auto":
        return AUTO_PARTS if bool((person.keypoints[list(_TORSO_JOINTS), 2] > 0).all()) else "silhouette"
    return mode


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        tmp.write_bytes(src.read_bytes())
    os.replace(tmp, dst)


class _Log:
    """photos.json: one record per photo key, rewritten atomically."""

    def __init__(self, root: Path) -> None:
        self.path = root / PHOTOS_LOG
        self.records: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            try:
                obj = json.loads(self.path.read_text(encoding="utf-8"))
                self.records = {r["key"]: r for r in obj.get("photos", []) if isinstance(r, dict) and "key" in r}
            except (ValueError, KeyError, TypeError):
                self.records = {}  # unreadable log: redo everything (the dataset items are replaced)

    def by_source(self) -> dict[str, dict[str, Any]]:
        return {r["source"]: r for r in self.records.values()}

    def flush(self) -> None:
        atomic_write_json(self.path, {"photos": list(self.records.values())})


def detect_photos(
    inputs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: PhotoConfig | None = None,
    *,
    progress: bool = True,
) -> dict[str, Any]:
    """Detect the people of every photo under ``inputs`` (files and/or folders) and write the
    dataset ``out_dir`` (module docstring). Returns ``{"photos", "people", "no_person",
    "failed": [{"source", "error"}], "skipped", "dataset"}``; ``skipped`` counts the photos read
    before and unchanged, an unchanged unreadable one counts in ``failed`` only. Bad photos are
    recorded and skipped."""
    cfg = config or PhotoConfig()
    out = Path(out_dir)
    bad_inputs: list[dict[str, str]] = []
    named: list[Path] = []
    for p in inputs:  # a file input that is not named like a photo is one bad item, not a bad run
        if Path(p).is_file():
            try:
                collect_photos([p])  # only checks the name; folders are walked once, below
            except PhotoError as e:
                bad_inputs.append({"source": str(p), "error": str(e)})
                continue
        named.append(Path(p))
    pairs = collect_photos(named) if named else []
    paths = [f for f, _ in pairs]
    stems = {f: s for f, s in pairs}
    writer = DatasetWriter(out)
    for stale in [*out.rglob(".*.tmp"), *out.rglob("*.jpg.tmp")]:  # left by a killed run
        stale.unlink(missing_ok=True)
    log = _Log(out)
    done_keys = set(log.records)
    old_by_source = log.by_source()
    settings = _settings_hash(cfg)
    stats = {"photos": len(paths) + len(bad_inputs), "people": 0, "no_person": 0, "failed": list(bad_inputs),
             "skipped": 0, "dataset": str(out)}  # fmt: skip
    detector: PersonDetector | None = None
    bar = tqdm(total=len(paths), desc="detect", unit="photo", disable=not progress)
    pending = 0
    try:
        for path in paths:
            source = str(path)
            try:
                key = _photo_key(path, settings)
            except OSError as e:
                stats["failed"].append({"source": source, "error": f"{path}: cannot stat: {e.strerror}"})
                bar.update(1)
                continue
            if key in done_keys:
                rec = log.records[key]
                stats["people"] += len(rec.get("people", []))
                stats["no_person"] += rec.get("status") == "no_person"
                if rec.get("status") == "failed":  # unchanged and still unreadable: counted once, as failed
                    stats["failed"].append({"source": source, "error": rec.get("error", "")})
                else:
                    stats["skipped"] += 1
                bar.update(1)
                continue
            old = old_by_source.get(source)
            if old is not None:  # the photo changed since it was detected: drop its old people
                log.records.pop(old["key"], None)
                for s in old.get("people", []):
                    writer.remove(s)
            stem = stems[path]
            rec: dict[str, Any] = {"key": key, "source": source, "stem": stem, "people": []}
            t0 = time.perf_counter()
            try:
                photo = read_photo(path, max_side=cfg.max_side)
                if detector is None:
                    detector = PersonDetector(cfg.detect)
                people = detector.detect(photo.rgb)
                rec.update(size=list(photo.original_size), scale=photo.scale)
                if not people:
                    rec["status"] = "no_person"
                    stats["no_person"] += 1
                else:
                    _write_people(writer, photo, people, stem, cfg, rec)
                    rec["status"] = "ok"
                    stats["people"] += len(people)
            except PhotoError as e:
                rec.update(status="failed", error=str(e))
                stats["failed"].append({"source": source, "error": str(e)})
            except (ValueError, OSError, RuntimeError, MemoryError) as e:
                msg = f"{path}: {type(e).__name__}: {' '.join(str(e).split())}"
                rec.update(status="failed", error=msg)
                stats["failed"].append({"source": source, "error": msg})
            rec["seconds"] = round(time.perf_counter() - t0, 3)
            log.records[key] = rec
            pending += 1
            if pending >= cfg.flush_every:
                writer.flush()
                log.flush()
                pending = 0
            bar.update(1)
            bar.set_postfix(people=stats["people"])
    finally:
        bar.close()
        writer.close()
        log.flush()
        if detector is not None:
            detector.close()
    return stats


def _write_people(writer: Any, photo: Any, people: list[Person], stem: str, cfg: PhotoConfig, rec: dict) -> None:
    H, W = photo.rgb.shape[:2]
    K, cam_src = _camera(photo, cfg)
    data = _jpeg(photo.rgb, cfg.jpeg_quality)
    first: Path | None = None
    masks = masks_of(photo.rgb, people, cfg.parts)
    for k, (person, pm) in enumerate(zip(people, masks, strict=True), start=1):
        s = person_stem(stem, k)
        mask = pm.mask
        extras = {
            "image": {"source": str(photo.path), "camera_source": cam_src, "photo_scale": round(float(photo.scale), 6)},
            "annotation": {
                "keypoint_scores": [round(float(v), 4) for v in person.scores],
                "score": round(float(person.score), 4),
                "parts_source": pm.source,
            },
        }
        if pm.agreement is not None:
            extras["annotation"]["parts_agreement"] = pm.agreement
        if first is None:
            writer.add(s, person.keypoints, person.bbox, W, H, K=K, image=data, mask=mask, file_name=s + ".jpg",
                       replace=True, extras=extras)  # fmt: skip
            first = writer.root / IMAGES_DIR / (s + ".jpg")
        else:
            _link_or_copy(first, writer.root / IMAGES_DIR / (s + ".jpg"))
            writer.add(s, person.keypoints, person.bbox, W, H, K=K, image=None, mask=mask, file_name=s + ".jpg",
                       replace=True, extras=extras)  # fmt: skip
        rec["people"].append(s)
