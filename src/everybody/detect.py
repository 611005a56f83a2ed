"""People in photos: 2D keypoints, a silhouette and a box per person, offline.

The detector is MediaPipe's BlazePose (legacy ``solutions.pose``, the "full" landmark model,
its person detector and its segmentation output), whose weights ship inside the
``mediapipe==0.10.21`` wheel (the ``photo`` extra): nothing is downloaded at run time. We chose
it over OpenCV's HOG people detector (also in that wheel set) because it gives keypoints and a
person mask in one pass and finds people seen from any side, cut at the waist or sitting,
where HOG only finds upright full-body pedestrians (README, "Photos").

BlazePose finds one person per call. To find everyone, ``detect_people`` repeats the call on
a copy of the photo in which every person found so far is painted over (their segmentation
mask, dilated, and the box of their keypoints' core, filled with grey), until no one new is
found or ``DetectConfig.max_people`` are found. A detection is a person when at least
``min_keypoints`` COCO keypoints are visible, among them a shoulder and a hip or the nose
(full or upper body); a detection that mostly overlaps an earlier one ends the search.

Keypoints: BlazePose's 33 landmarks map one to one onto COCO-17 (``BLAZEPOSE_TO_COCO``; "left"
is the subject's left in both). ``v = 2`` where BlazePose's visibility is at least
``visible``, ``v = 1`` from ``occluded`` up (BlazePose still places hidden joints about where they
are: median error 0.12 torso lengths at visibility 0.1-0.2, against 0.06 for visible ones), else 0; landmarks outside the image are always
``v = 0`` (BlazePose extrapolates legs below a portrait's frame; they must carry no signal).
``scores`` keep the raw visibilities. Pixels follow FORMAT.md: the centre of pixel (i, j) is
(j + 0.5, i + 0.5), which is what BlazePose's normalised coordinates times (W, H) give.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BLAZEPOSE_TO_COCO", "DetectConfig", "Person", "PersonDetector", "detect_people", "load_mediapipe",
           "MissingExtra"]

# COCO-17 order (FORMAT.md) -> BlazePose landmark index
BLAZEPOSE_TO_COCO = (0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)
_CORE = (5, 6, 11, 12)  # COCO shoulders and hips
_FILL = 127  # grey painted over people already found


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message says which extra to install."""


@dataclass(frozen=True)
class DetectConfig:
    """Settings of ``detect_people``. Thresholds are BlazePose visibilities in [0, 1]."""

    max_people: int = 6
    min_detection: float = 0.5  # BlazePose person-detector confidence
    visible: float = 0.5  # visibility >= this: v = 2
    occluded: float = 0.1  # visibility >= this: v = 1 (else v = 0); see the README for the choice
    min_keypoints: int = 5  # visible COCO keypoints (v > 0) for a detection to count as a person
    mask_threshold: float = 0.5  # segmentation probability of the person's pixels
    min_box_px: float = 24.0  # smaller people are ignored (too few pixels to fit)
    duplicate_iou: float = 0.5  # a detection overlapping an earlier one this much ends the search


@dataclass
class Person:
    """One detected person, in the pixels of the image given to ``detect_people``.

    keypoints: (17, 3) float32 COCO-17 (x, y, v); scores: (17,) float32 BlazePose visibilities;
    mask: (H, W) bool silhouette; bbox: (4,) float32 (x, y, w, h), the union of the mask and the
    labelled keypoints, clipped to the image; score: mean visibility of the labelled keypoints.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    mask: np.ndarray
    bbox: np.ndarray
    score: float
    notes: list[str] = field(default_factory=list)


def load_mediapipe():
    """The ``mediapipe`` module (the ``photo`` extra), its C++ logging quietened; ``MissingExtra``
    (an ImportError) naming the extra when it is not installed."""
    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's C++ warnings, before it loads
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    try:
        import mediapipe as mp  # the photo extra (optional), and a heavy import: only when detecting
    except ImportError as e:
        raise MissingExtra(
            f"detecting people needs MediaPipe ({e}); install the photo extra: pip install 'everybody[photo]'"
        ) from None
    return mp


class _quiet_stderr:
    """Silence file descriptor 2 (MediaPipe's C++ logging writes there before any log setting
    applies); Python exceptions are unaffected."""

    def __enter__(self) -> None:
        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            os.close(null)
        except OSError:
            self._saved = None

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)


class PersonDetector:
    """A BlazePose instance (static images, "full" model, segmentation on); reuse it across photos."""

    def __init__(self, config: DetectConfig | None = None) -> None:
        self.config = config or DetectConfig()
        mp = load_mediapipe()
        with _quiet_stderr():
            self._pose = mp.solutions.pose.Pose(
                static_image_mode=True,
                model_complexity=1,  # the only landmark model inside the wheel
                enable_segmentation=True,
                min_detection_confidence=self.config.min_detection,
            )

    def close(self) -> None:
        self._pose.close()

    def __enter__(self) -> PersonDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _once(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """One BlazePose call: (33, 4) landmarks (x px, y px, z, visibility) and (H, W) mask probability."""
        with _quiet_stderr():
            res = self._pose.process(np.ascontiguousarray(rgb))
        if res.pose_landmarks is None:
            return None
        H, W = rgb.shape[:2]
        lm = np.array([[p.x * W, p.y * H, p.z, p.visibility] for p in res.pose_landmarks.landmark], np.float32)
        seg = res.segmentation_mask if res.segmentation_mask is not None else np.zeros((H, W), np.float32)
        return lm, np.asarray(seg, np.float32)

    def detect(self, rgb: np.ndarray) -> list[Person]:
        """Every person in an (H, W, 3) uint8 RGB image (see the module docstring)."""
        return detect_people(rgb, self)


def _to_coco(lm: np.ndarray, W: int, H: int, cfg: DetectConfig) -> tuple[np.ndarray, np.ndarray]:
    sel = lm[list(BLAZEPOSE_TO_COCO)]
    x, y, vis = sel[:, 0], sel[:, 1], sel[:, 3]
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    v = np.where(vis >= cfg.visible, 2, np.where(vis >= cfg.occluded, 1, 0))
    v = np.where(inside, v, 0)
    kp = np.stack([x, y, v.astype(np.float32)], -1).astype(np.float32)
    kp[v == 0, :2] = 0.0
    return kp, vis.astype(np.float32)


def _box_of(points: np.ndarray) -> np.ndarray:
    lo, hi = points.min(0), points.max(0)
    return np.concatenate([lo, hi - lo]).astype(np.float32)


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x, y, w, h) boxes."""
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def _person_mask(prob: np.ndarray, kp: np.ndarray, threshold: float) -> np.ndarray:
    """The segmentation's connected components that touch the person's labelled keypoints (or,
    where none does, the largest one)."""
    from scipy import ndimage

    fg = prob >= threshold
    if not fg.any():
        return fg
    lab, n = ndimage.label(fg)
    vis = kp[:, 2] > 0
    H, W = fg.shape
    xs = np.clip(kp[vis, 0].astype(np.int64), 0, W - 1)
    ys = np.clip(kp[vis, 1].astype(np.int64), 0, H - 1)
    hit = np.unique(lab[ys, xs])
    hit = hit[hit > 0]
    if hit.size == 0:
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        sizes[0] = 0
        hit = np.array([int(sizes.argmax())])
    return np.isin(lab, hit)


def _erase(work: np.ndarray, mask: np.ndarray, kp: np.ndarray) -> None:
    """Paint a found person over (in place): the dilated mask and the box of the core keypoints."""
    from scipy import ndimage

    H, W = mask.shape
    vis = kp[:, 2] > 0
    if vis.any():
        box = _box_of(kp[vis, :2])
        size = max(float(box[2]), float(box[3]), 8.0)
    else:
        box, size = np.array([0, 0, 0, 0], np.float32), 8.0
    if mask.any():
        ys, xs = np.nonzero(mask)
        r = int(max(2, round(0.03 * size)))
        y0, y1 = max(0, ys.min() - r), min(H, ys.max() + r + 1)
        x0, x1 = max(0, xs.min() - r), min(W, xs.max() + r + 1)
        sub = ndimage.binary_dilation(mask[y0:y1, x0:x1], iterations=r)
        work[y0:y1, x0:x1][sub] = _FILL
    core = [k for k in _CORE if kp[k, 2] > 0]
    if len(core) >= 2:
        cb = _box_of(kp[core, :2])
        pad = 0.15 * max(float(cb[2]), float(cb[3]), 1.0)
        x0, y0 = int(max(0, cb[0] - pad)), int(max(0, cb[1] - pad))
        x1, y1 = int(min(W, cb[0] + cb[2] + pad + 1)), int(min(H, cb[1] + cb[3] + pad + 1))
        work[y0:y1, x0:x1] = _FILL


def _is_person(kp: np.ndarray, cfg: DetectConfig) -> bool:
    v = kp[:, 2] > 0
    shoulder = bool(v[5] or v[6])
    anchor = bool(v[11] or v[12] or v[0])
    return int(v.sum()) >= cfg.min_keypoints and shoulder and anchor


def detect_people(rgb: np.ndarray, detector: PersonDetector | None = None) -> list[Person]:
    """All people in an (H, W, 3) uint8 RGB image, largest box first (see the module docstring)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"image: expected (H, W, 3) uint8 RGB, got {rgb.dtype} {tuple(rgb.shape)}")
    own = detector is None
    det = detector or PersonDetector()
    cfg = det.config
    H, W = rgb.shape[:2]
    work = rgb.copy()
    people: list[Person] = []
    try:
        for _ in range(cfg.max_people):
            found = det._once(work)
            if found is None:
                break
            q = _describe(*found, W, H, cfg)
            if q is None or any(box_iou(q.bbox, p.bbox) > cfg.duplicate_iou for p in people):
                break
            _erase(work, q.mask, q.keypoints)
            if _is_person(q.keypoints, cfg) and max(q.bbox[2], q.bbox[3]) >= cfg.min_box_px:
                people.append(q)
        if len(people) > 1:
            people = [_refine(rgb, people, k, det) for k in range(len(people))]
    finally:
        if own:
            det.close()
    people.sort(key=lambda p: -float(p.bbox[2] * p.bbox[3]))
    return people


def _describe(lm: np.ndarray, prob: np.ndarray, W: int, H: int, cfg: DetectConfig) -> Person | None:
    """A Person from one BlazePose result in an image of size (W, H), or None when empty."""
    kp, scores = _to_coco(lm, W, H, cfg)
    mask = _person_mask(prob, kp, cfg.mask_threshold)
    vis = kp[:, 2] > 0
    pts = kp[vis, :2]
    if mask.any():
        ys, xs = np.nonzero(mask)
        pts = np.concatenate([pts, np.stack([xs, ys], -1).astype(np.float32), np.stack([xs + 1, ys + 1], -1)])
    if len(pts) == 0:
        return None
    bbox = _box_of(pts)
    bbox[2:] = np.minimum(bbox[:2] + bbox[2:], [W, H]) - bbox[:2]
    score = float(scores[vis].mean()) if vis.any() else 0.0
    return Person(keypoints=kp, scores=scores, mask=mask, bbox=bbox, score=score)


def _refine(rgb: np.ndarray, people: list[Person], k: int, det: PersonDetector) -> Person:
    """Person k detected again alone: the others painted over, in a crop around its box (the
    search's later detections run on a photo with grey holes and are less precise)."""
    H, W = rgb.shape[:2]
    p = people[k]
    x, y, w, h = (float(v) for v in p.bbox)
    side = 1.3 * max(w, h)
    cx, cy = x + w / 2, y + h / 2
    x0, y0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
    x1, y1 = int(min(W, cx + side / 2)), int(min(H, cy + side / 2))
    work = rgb.copy()
    for j, q in enumerate(people):
        if j != k:
            work[q.mask & ~p.mask] = _FILL
    crop = work[y0:y1, x0:x1]
    found = det._once(crop)
    if found is None:
        return p
    lm, prob = found
    lm = lm.copy()
    lm[:, 0] += x0
    lm[:, 1] += y0
    full = np.zeros((H, W), np.float32)
    full[y0:y1, x0:x1] = prob
    q = _describe(lm, full, W, H, det.config)
    if q is None or box_iou(q.bbox, p.bbox) < 0.5 or not _is_person(q.keypoints, det.config):
        return p
    return q
