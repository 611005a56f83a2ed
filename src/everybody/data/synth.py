"""The synthetic world: Anny bodies rendered into datasets in the FORMAT.md layout.

>>> from everybody.data.synth import SynthConfig, generate
>>> summary = generate("data/obese", split="obese", n=256, seed=1, config=SynthConfig())

Splits (``SPLITS``)
-------------------
* ``train``: adults with BMI <= ``bmi_train_max`` (27), the biased training distribution.
* ``standard``: the same distribution as ``train`` from disjoint random streams (a test split).
* ``obese``: adults with BMI >= ``bmi_obese_min`` (30) only (a test split).
* ``pool``: the whole adult population (all BMIs; about 16 % >= 30 with the default shape
  distribution), written without ``gt/``: the 2D-only data for pseudo-labelling.

Bodies come from ``shapes.py`` (Anny's calibrated sampler for gender, age, height, proportions;
Beta weight/muscle; rejection sampling on BMI), poses from ``poses.py`` (families, limits,
self-intersection rejection, random yaw and mild pitch/roll).

Camera and placement
--------------------
Perspective, OpenCV frame, camera at the origin, R = I: the gt ``vertices`` / ``joints3d`` are the
body model's output with the chosen ``transl``. Focal length f ~ U(``focal_range``) x
``image_size`` / 256 (fx = fy, principal point at the image centre). The body is placed (depth
and lateral offset, a few fixed-point iterations on the exact projection) so that its tight
projected box, grown by a detector-like margin m ~ U(``box_margin_range``), spans a fraction
U(``fill_range``) of the image along its longer side, at a random position inside the image.

Per item (stem ``{split}_{index:06d}``)
---------------------------------------
* ``masks/<stem>.png``: six-part labels (0 background, 1 head, 2 torso, 3/4 left/right arm, 5/6
  left/right leg) of the nearest surface at each pixel centre (z-buffer), plus boundary noise.
  ``rasterizer="fast"`` (default) uses ``fast_rasterize`` below, ``"exact"`` the project's
  ``everybody.render.rasterize``; both follow the same rules and agree pixel for pixel in the tests.
* ``images/<stem>.png``: Lambertian RGB (``shading.py``) from the same rasterisation.
* ``annotations.json``: COCO-17 keypoints (x, y, v) in pixels, bbox = tight box of the written
  mask, camera K.
* ``gt/<stem>.npz`` (not for ``pool``): FORMAT.md schema (full-resolution topology), anthropometry
  JSON, and the extension key ``keypoints2d_clean`` (17, 3) float32: the exact projected
  keypoints with their clean visibility (x, y kept even where v = 0 because out of the image).
  ``params`` JSON holds Anny's pose/shape/transl (``pose[0]``, the root, is the global rotation
  in the camera frame: view x upright x pelvis tilt), ``K``, and ``synth`` metadata (split,
  index, pose family, view angles, pose rounds).

Keypoint visibility (clean)
---------------------------
A keypoint projected outside the image (or behind the camera) gets v = 0. Otherwise the ray
through the centre of its pixel is cast against the front-facing faces of the (watertight)
mesh, i.e. the surfaces where the ray enters the body. It is occluded (v = 1) if (a) the ray
enters a body part other than the keypoint's own parts (``KEYPOINT_PARTS``: head for the face
points, torso + arm for a shoulder, torso + leg for a hip, the limb for the others) more than
5 mm in front of it, or (b) the first surface hit is farther than max(``occlusion_min_m``,
``occlusion_radius_factor`` x r) from the keypoint, r being the distance from the keypoint to the
nearest mesh vertex (the local body radius): the point is hidden deep behind its own part, e.g.
the far ear seen through the head or a wrist behind its own hand. Otherwise v = 2. Layered
geometry inside one part (eyelids and eyeballs, skin folds) never occludes its own keypoints.

Annotation noise (not applied with ``clean=True``; defaults are mild)
-------------------------------------------------------------------
* keypoints: Gaussian jitter of std ``kp_jitter`` x max(box w, h) (default 1 %), each labelled
  keypoint dropped (v -> 0) with probability ``kp_drop`` (3 %); jittered points leaving the image
  get v = 0.
* masks: in random ``mask_noise_block``-pixel blocks (probability ``mask_noise_prob``), part
  boundaries move by ``mask_noise`` pixels (grey dilation by max-pooling the label map, or
  erosion by min-pooling, chosen per block).

Wide world (``poses="wide"``, ``WideConfig``)
-------------------------------------------
The same bodies, splits, rendering, visibility rule and noise, with a broader pose, view and
camera distribution (``everybody synth --poses wide``):

* poses from ``poses_wide.py`` (fifteen families: today's five plus running, kicking, lunge,
  throwing, dance, sitting on the ground, crouching, kneeling, arms overhead, arms crossed;
  wider limits; more self-intersection queries and Anny's mesh-collision check);
* view: yaw over the full circle (back to the camera included), pitch up to +-45 and roll up to
  +-30 degrees (uniform);
* camera: focal length log-uniform in 160..1000 px at 256 px (short focal lengths put the
  camera close, so near limbs are strongly foreshortened); every vertex at least
  ``min_depth_m`` (0.5 m) in front of the camera;
* framing (``FRAMINGS``, probabilities ``framing_probs`` 0.6 / 0.2 / 0.2): "full" places the
  whole body as in the standard world; "knees" and "waist" place only the vertices above the
  knees / the waist (head, chest, shoulders, upper arms) so that the frame cuts the body there
  and the rest leaves the image. Truncated keypoints get v = 0 (the existing rule: outside the
  image), the mask is cut at the image border, and ``bbox`` is the box of the visible mask;
* occluders (``occluders.py``): 0-2 flat shapes pasted over the image. Occluded pixels are
  background in the mask, covered visible keypoints become v = 1 (labelled, not visible),
  ``gt/<stem>.npz`` has the extension ``occluder_mask`` (H, W) uint8;
* ``params.synth`` also records ``poses``, ``framing`` and ``occluders`` (count); the ground
  truth (3D, ``keypoints2d_clean`` positions) stays exact.

``synth.json`` of a standard dataset is unchanged (no ``poses`` / ``wide`` keys), and so is
every standard file: ``poses="standard"`` draws exactly the same random streams as before.
The wide world draws its own layout (512 pose uniforms per round, 6 camera uniforms, then the
occluder uniforms), so wide datasets are reproducible in the same way.

Reproducibility and resuming
----------------------------
Item i draws all of its random numbers from its own ``torch.Generator`` seeded from
blake2b(seed, split, i), so streams of different splits never overlap and the random parameters
of an item do not depend on n. Items are computed in fixed chunks of ``batch_size``
([k * batch_size, (k + 1) * batch_size), always the whole chunk, so floating-point batching is
identical between runs); the same arguments give byte-identical files (with the same torch
build; ``num_threads`` fixes the thread count, which changes float rounding). The noise streams are drawn whether or not ``clean`` is set, so a clean and a noisy run
with the same seed hold the same bodies, cameras and images. Every file is written atomically and annotations.json is rewritten after each chunk;
a rerun into the same directory skips items already recorded, so an interrupted run resumes
where it stopped and produces the same files as an uninterrupted one. ``synth.json`` in the
dataset root records split, seed and config; a rerun with different ones raises ValueError.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as Fnn
from torch import Tensor

from everybody.data.occluders import NUM_OCCLUDER_UNIFORMS, OccluderConfig, sample_occluders
from everybody.data.poses import (
    FAMILIES,
    NUM_VIEW_UNIFORMS,
    PoseConfig,
    PoseSampler,
    dominant_bone_names,
    sample_poses,
    sample_view,
)
from everybody.data.poses_wide import WIDE_FAMILIES, WIDE_FAMILY_WEIGHTS, WidePoseSampler
from everybody.data.shading import NUM_APPEARANCE_UNIFORMS, ShadingConfig, sample_appearance, shade
from everybody.data.shapes import ShapeConfig, ShapeSampler, sample_shapes

__all__ = [
    "SPLITS",
    "POSE_DISTRIBUTIONS",
    "FRAMINGS",
    "SynthConfig",
    "WideConfig",
    "generate",
    "item_seed",
    "fast_rasterize",
    "keypoint_visibility",
]

SPLITS: tuple[str, ...] = ("train", "standard", "obese", "pool")
META_FILE = "synth.json"
# Candidate bodies per rejection round, by split (about 1 / acceptance rate; part of the streams' layout).
SHAPE_CANDIDATES: dict[str, int] = {"train": 1, "standard": 1, "obese": 6, "pool": 1}
_NUM_CAMERA_UNIFORMS = 5
_NUM_WIDE_CAMERA_UNIFORMS = 6  # focal, margin, fill, offset x/y, framing
POSE_DISTRIBUTIONS: tuple[str, ...] = ("standard", "wide")
FRAMINGS: tuple[str, ...] = ("full", "knees", "waist")  # wide world: what the camera frames
# SynthConfig fields that ``poses="wide"`` replaces by WideConfig's (left out of its synth.json)
_WIDE_REPLACES = ("family_weights", "pitch_max", "roll_max", "pose_max_rounds", "focal_range",
                  "box_margin_range", "fill_range")  # fmt: skip


@dataclass
class WideConfig:
    """The wide world's pose, view and camera distribution (``SynthConfig(poses="wide")``; see
    "Wide world" in the module docstring). Angles in degrees, lengths in metres, pixels at
    256-pixel images (scaled with ``image_size``)."""

    family_weights: tuple[float, ...] = WIDE_FAMILY_WEIGHTS  # poses_wide.WIDE_FAMILIES order
    pitch_max: float = 45.0  # |pitch| (about the camera x axis) uniform up to this
    roll_max: float = 30.0  # |roll| (about the optical axis) uniform up to this
    pose_max_rounds: int = 12  # rejection rounds (same family) before the conservative fallback
    focal_range: tuple[float, float] = (160.0, 1000.0)  # log-uniform; short focal = close camera
    box_margin_range: tuple[float, float] = (1.05, 1.3)  # growth of the framed part's tight box
    fill_range: tuple[float, float] = (0.65, 1.0)  # grown framed box's longer side / image side
    framing_probs: tuple[float, ...] = (0.6, 0.2, 0.2)  # FRAMINGS order: full body, knees up, waist up
    min_depth_m: float = 0.5  # every vertex at least this far in front of the camera
    occluder_count_probs: tuple[float, ...] = (0.55, 0.3, 0.15)  # 0, 1, 2 occluders per image
    occluder_size_range: tuple[float, float] = (0.15, 0.45)  # longer half-axis / body box side
    occluder_max_cover: float = 0.5  # occluders hiding more of the body than this are dropped

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"WideConfig.{name}: {why}, got {getattr(self, name)!r}")

        w = tuple(float(x) for x in self.framing_probs)
        if len(w) != len(FRAMINGS) or min(w) < 0 or sum(w) <= 0:
            raise bad(
                "framing_probs", f"expected {len(FRAMINGS)} non-negative weights ({', '.join(FRAMINGS)})"
            )
        for name in ("focal_range", "box_margin_range", "fill_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise bad(name, "expected 0 < lo <= hi")
        if self.box_margin_range[0] < 1.0:
            raise bad("box_margin_range", "expected a margin >= 1")
        if self.fill_range[1] > 1.0:
            raise bad("fill_range", "expected fractions <= 1")
        if self.min_depth_m <= 0:
            raise bad("min_depth_m", "expected > 0")
        self.occluder_config()

    def occluder_config(self) -> OccluderConfig:
        return OccluderConfig(
            count_probs=tuple(self.occluder_count_probs),
            size_range=tuple(self.occluder_size_range),
            max_cover=self.occluder_max_cover,
        )


@dataclass
class SynthConfig:
    """Every option of the synthetic world, with its default. Angles in degrees, lengths in metres,
    pixel quantities at ``image_size`` unless stated."""

    image_size: int = 256  # square images
    batch_size: int = 32  # bodies per chunk (forward, rendering); part of an item's identity
    clean: bool = False  # no annotation noise at all
    # annotation noise
    kp_jitter: float = 0.01  # keypoint jitter std, fraction of max(bbox w, h)
    kp_drop: float = 0.03  # probability that a labelled keypoint is dropped (v -> 0)
    mask_noise: int = 1  # part-boundary noise radius in pixels (0 = none)
    mask_noise_prob: float = 0.5  # fraction of boundary blocks that move
    mask_noise_block: int = 8  # block size in pixels of the boundary noise field
    # body distribution (shapes.py)
    bmi_train_max: float = 27.0  # train / standard: BMI <= this
    bmi_obese_min: float = 30.0  # obese: BMI >= this
    gender_range: tuple[float, float] = (0.0, 1.0)  # Anny gender, uniform (0 male, 1 female)
    age_years: tuple[float, float] = (18.0, 65.0)  # morphological age, uniform, mapped by Anny's calibration
    weight_beta: tuple[float, float] = (2.0, 1.0)  # Beta(a, b) of Anny's weight phenotype
    muscle_beta: tuple[float, float] = (1.0, 3.0)  # Beta(a, b) of Anny's muscle phenotype
    shape_max_rounds: int = 64  # BMI rejection rounds before giving up (RuntimeError)
    # poses and view (poses.py)
    # pose family weights in poses.FAMILIES order: standing, walking, sitting, arms_raised, bending
    family_weights: tuple[float, ...] = (0.3, 0.25, 0.15, 0.15, 0.15)
    yaw_range: tuple[float, float] = (-180.0, 180.0)  # about the vertical axis, 0 = facing the camera
    pitch_max: float = 15.0  # |pitch| uniform up to this
    roll_max: float = 8.0  # |roll| uniform up to this
    penetration_tol_m: float = 0.02  # self-intersection: depth inside the torso / legs that rejects a pose
    min_penetrating_points: int = 2
    pose_max_rounds: int = 8  # rejection rounds before the conservative fallback pose
    # camera
    focal_range: tuple[float, float] = (300.0, 700.0)  # pixels for a 256-pixel image (scaled with image_size)
    box_margin_range: tuple[float, float] = (1.1, 1.3)  # detector-like growth of the tight box
    fill_range: tuple[float, float] = (0.8, 1.0)  # grown box's longer side / image side
    # keypoint visibility
    occlusion_radius_factor: float = 2.5  # see "Keypoint visibility" in the module docstring
    occlusion_min_m: float = 0.05
    # appearance (shading.py)
    images: bool = True  # write images/ (RGB)
    ambient: tuple[float, float] = (0.25, 0.5)  # ambient light fraction range
    clothing_prob: float = 0.8  # shirt / trousers colours (else skin everywhere)
    gradient_prob: float = 0.7  # gradient background (else plain)
    pixel_noise: float = 0.01  # std of the additive pixel noise (colours in [0, 1])
    png_compress_level: int = 1  # zlib level of the RGB PNGs (deterministic)
    # renderer: "fast" (this module's front-face z-buffer, same sampling and depth rules as
    # everybody.render.rasterize) or "exact" (everybody.render.rasterize, float64, two-sided)
    rasterizer: Literal["fast", "exact"] = "fast"
    # torch intra-op threads while generating (restored afterwards; 0 = leave torch's setting). Fixed
    # so that files are byte-identical on machines with other core counts; one thread is also the
    # fastest on a busy 2-core machine (the work is many mid-sized ops).
    num_threads: int = 1
    # pose / camera distribution: "standard" (the fields above; today's splits) or "wide" (``wide``
    # replaces family_weights, pitch/roll, pose_max_rounds, focal/margin/fill; adds close-ups and occluders)
    poses: Literal["standard", "wide"] = "standard"
    wide: WideConfig = field(default_factory=WideConfig)

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"SynthConfig.{name}: {why}, got {getattr(self, name)!r}")

        if not isinstance(self.image_size, int) or self.image_size < 16:
            raise bad("image_size", "expected an integer >= 16")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise bad("batch_size", "expected an integer >= 1")
        for name in ("kp_jitter", "pixel_noise", "occlusion_min_m", "occlusion_radius_factor"):
            if getattr(self, name) < 0:
                raise bad(name, "expected >= 0")
        for name in ("kp_drop", "mask_noise_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise bad(name, "expected a probability in [0, 1]")
        if not isinstance(self.mask_noise, int) or self.mask_noise < 0:
            raise bad("mask_noise", "expected an integer radius >= 0 (pixels)")
        if self.mask_noise_block < 1:
            raise bad("mask_noise_block", "expected >= 1")
        for name in ("focal_range", "box_margin_range", "fill_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise bad(name, "expected 0 < lo <= hi")
        if self.box_margin_range[0] < 1.0:
            raise bad("box_margin_range", "expected a margin >= 1")
        if self.fill_range[1] > 1.0:
            raise bad("fill_range", "expected fractions <= 1")
        if self.bmi_train_max >= self.bmi_obese_min:
            raise bad("bmi_train_max", f"must be below bmi_obese_min ({self.bmi_obese_min})")
        if self.rasterizer not in ("fast", "exact"):
            raise bad("rasterizer", "expected 'fast' or 'exact'")
        if not isinstance(self.num_threads, int) or self.num_threads < 0:
            raise bad("num_threads", "expected an integer >= 0")
        if not 0 <= self.png_compress_level <= 9:
            raise bad("png_compress_level", "expected 0..9")
        if self.poses not in POSE_DISTRIBUTIONS:
            raise bad("poses", f"expected one of {', '.join(POSE_DISTRIBUTIONS)}")
        if isinstance(self.wide, dict):  # from a synth.json record
            self.wide = WideConfig(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in self.wide.items()}
            )
        if not isinstance(self.wide, WideConfig):
            raise bad("wide", "expected a WideConfig")
        # validate the sub-configs early (they raise with their own field names)
        self.shape_config()
        self.pose_config()
        self.shading_config()

    def shape_config(self) -> ShapeConfig:
        return ShapeConfig(
            gender_range=tuple(self.gender_range),
            age_years=tuple(self.age_years),
            weight_beta=tuple(self.weight_beta),
            muscle_beta=tuple(self.muscle_beta),
            max_rounds=self.shape_max_rounds,
        )

    def pose_config(self) -> PoseConfig:
        if self.poses == "wide":
            w = self.wide
            return PoseConfig(
                family_weights=tuple(w.family_weights),
                yaw_range=tuple(self.yaw_range),
                pitch_max=w.pitch_max,
                roll_max=w.roll_max,
                penetration_tol_m=self.penetration_tol_m,
                min_penetrating_points=self.min_penetrating_points,
                max_rounds=w.pose_max_rounds,
                families=WIDE_FAMILIES,
            )
        return PoseConfig(
            family_weights=tuple(self.family_weights),
            yaw_range=tuple(self.yaw_range),
            pitch_max=self.pitch_max,
            roll_max=self.roll_max,
            penetration_tol_m=self.penetration_tol_m,
            min_penetrating_points=self.min_penetrating_points,
            max_rounds=self.pose_max_rounds,
        )

    def shading_config(self) -> ShadingConfig:
        return ShadingConfig(
            ambient=tuple(self.ambient),
            clothing_prob=self.clothing_prob,
            gradient_prob=self.gradient_prob,
            pixel_noise=self.pixel_noise,
        )

    def to_json(self) -> dict[str, Any]:
        """JSON record (synth.json). ``poses="standard"`` records exactly today's keys (no
        ``poses`` / ``wide``), so existing standard datasets keep matching their record."""

        def plain(v: Any) -> Any:
            if isinstance(v, (tuple, list)):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return v

        d = plain(asdict(self))
        if self.poses == "standard":
            d.pop("poses")
            d.pop("wide")
        else:
            for k in _WIDE_REPLACES:
                d.pop(k)
        return d

    def bmi_range(self, split: str) -> tuple[float, float]:
        if split in ("train", "standard"):
            return (0.0, self.bmi_train_max)
        if split == "obese":
            return (self.bmi_obese_min, float("inf"))
        return (0.0, float("inf"))


# ----------------------------------------------------------------------------------------------
# Per-item random streams
# ----------------------------------------------------------------------------------------------


def item_seed(seed: int, split: str, index: int) -> int:
    """63-bit seed of item ``index`` of ``split`` (blake2b of the three; streams never collide)."""
    h = hashlib.blake2b(f"everybody-synth/v1/{int(seed)}/{split}/{int(index)}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little") & ((1 << 63) - 1)


class _Streams:
    """One torch.Generator per item; ``uniform(idx, shape)`` stacks draws of items ``idx``."""

    def __init__(self, seeds: list[int]) -> None:
        self.gens = [torch.Generator().manual_seed(s) for s in seeds]

    def uniform(self, idx: Tensor, shape: tuple[int, ...]) -> Tensor:
        out = torch.empty(len(idx), *shape)
        for row, i in enumerate(idx.tolist()):
            torch.rand(shape, generator=self.gens[int(i)], out=out[row])
        return out

    def normal(self, idx: Tensor, shape: tuple[int, ...]) -> Tensor:
        out = torch.empty(len(idx), *shape)
        for row, i in enumerate(idx.tolist()):
            torch.randn(shape, generator=self.gens[int(i)], out=out[row])
        return out

    def all(self) -> Tensor:
        return torch.arange(len(self.gens))


# ----------------------------------------------------------------------------------------------
# Rasterisation and ray casting
# ----------------------------------------------------------------------------------------------


def _face_setup(pix: Tensor, depth: Tensor, faces: Tensor, near: float = 1e-4) -> dict[str, Tensor]:
    """Compact screen geometry of the front faces of a batch of meshes.

    A face is kept when it winds counter-clockwise on screen (y down: the outward faces of Anny and
    SMPL seen from outside) and all its vertices lie in front of ``near``. Returns ``body`` and
    ``face`` (K,) long, ``coef`` (K, 14) float32: the first vertex (ox, oy), the three edge
    functions e_k(q) = A_k qx' + B_k qy' + C_k of q' = q - o (inside <=> all e_k >= 0, e_k being the
    area weight of the vertex opposite edge k) and the inverse vertex depths; ``lo``/``hi`` (K, 2)
    the faces' screen boxes.
    """
    f = faces.to(device=pix.device, dtype=torch.long)
    B, F = pix.shape[0], f.shape[0]
    x = pix[..., 0].float()[:, f]  # (B, F, 3)
    y = pix[..., 1].float()[:, f]
    z = depth.float()[:, f]
    area = (x[..., 1] - x[..., 0]) * (y[..., 2] - y[..., 0]) - (y[..., 1] - y[..., 0]) * (
        x[..., 2] - x[..., 0]
    )
    zmin = torch.minimum(torch.minimum(z[..., 0], z[..., 1]), z[..., 2])
    ok = (area < 0) & (zmin > near) & torch.isfinite(area)
    keep = torch.nonzero(ok.reshape(-1))[:, 0]
    x, y, z = x.reshape(-1, 3)[keep], y.reshape(-1, 3)[keep], z.reshape(-1, 3)[keep]
    ox, oy = x[:, 0:1], y[:, 0:1]
    px, py = x - ox, y - oy
    dx = px.roll(-1, 1) - px
    dy = py.roll(-1, 1) - py
    # e_k = -cross(p_{k+1} - p_k, q - p_k) >= 0 inside a front (clockwise-area) face
    coef = torch.cat([ox, oy, dy, -dx, dx * py - dy * px, 1.0 / z], 1)

    def lo_hi(v: Tensor) -> tuple[Tensor, Tensor]:
        return (
            torch.minimum(torch.minimum(v[:, 0], v[:, 1]), v[:, 2]),
            torch.maximum(torch.maximum(v[:, 0], v[:, 1]), v[:, 2]),
        )

    (xl, xh), (yl, yh) = lo_hi(x), lo_hi(y)
    return {
        "body": torch.div(keep, F, rounding_mode="floor"),
        "face": keep % F,
        "coef": coef,
        "lo": torch.stack([xl, yl], 1),
        "hi": torch.stack([xh, yh], 1),
        "batch": torch.tensor([B, F]),
    }


def _inside(coef: Tensor, qx: Tensor, qy: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Point-in-triangle for pairs (coef (P, 14), pixel point (qx, qy) (P,)): (inside (P,) bool,
    depth (P,), perspective-correct barycentrics (P, 3)) (depth and barycentrics valid inside)."""
    qx = qx - coef[:, 0]
    qy = qy - coef[:, 1]
    e = coef[:, 2:5] * qx[:, None] + coef[:, 5:8] * qy[:, None] + coef[:, 8:11]
    inside = (e >= 0).all(1)
    lam = e[:, [1, 2, 0]]  # vertex k is opposite edge k + 1
    w = lam * coef[:, 11:14]
    wsum = w.sum(1)
    return inside, lam.sum(1) / wsum, w / wsum[:, None]


def fast_rasterize(
    pix: Tensor,
    depth: Tensor,
    faces: Tensor,
    size: tuple[int, int],
    near: float = 1e-4,
    setup: dict[str, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Front-face z-buffer: ``face_index`` (B, H, W) long (-1 bg), perspective-correct ``bary``
    (B, H, W, 3), ``zbuf`` (B, H, W) (inf bg).

    Same conventions as ``everybody.render.rasterize`` (pixel centres, 1/z interpolation, the
    nearest face wins, ties to the lower face index), but float32 local edge functions and only
    counter-clockwise (front) faces: on a closed outward mesh seen from outside the nearest
    surface is always front-facing, so the result matches the two-sided exact renderer except on
    pixel centres within float error of an edge. ``setup``: a ``_face_setup`` of the same inputs
    to reuse.
    """
    H, W = size
    B, F = pix.shape[0], faces.shape[0]
    with torch.no_grad():
        g = setup if setup is not None else _face_setup(pix, depth, faces, near)
        lo, hi = g["lo"], g["hi"]
        x0 = torch.ceil(lo[:, 0] - 0.5).clamp(0, W).long()
        y0 = torch.ceil(lo[:, 1] - 0.5).clamp(0, H).long()
        nx = (torch.floor(hi[:, 0] - 0.5).clamp(-1, W - 1).long() - x0 + 1).clamp_min(0)
        ny = (torch.floor(hi[:, 1] - 0.5).clamp(-1, H - 1).long() - y0 + 1).clamp_min(0)
        counts = nx * ny
        face = torch.repeat_interleave(torch.arange(counts.numel()), counts)
        local = torch.arange(face.numel()) - (torch.cumsum(counts, 0) - counts)[face]
        w = nx[face]
        row = y0[face] + torch.div(local, w, rounding_mode="floor")
        col = x0[face] + (local - torch.div(local, w, rounding_mode="floor") * w)
        inside, z, bary = _inside(g["coef"][face], col.float() + 0.5, row.float() + 0.5)
        idx = torch.nonzero(inside)[:, 0]
        face, z, bary = face[idx], z[idx], bary[idx]
        flat = g["body"][face] * F + g["face"][face]  # batch-flat face id, < 2^31
        key = (z.view(torch.int32).to(torch.long) << 31) | flat
        pixel = g["body"][face] * (H * W) + row[idx] * W + col[idx]
        best = torch.full((B * H * W,), torch.iinfo(torch.long).max, dtype=torch.long)
        best.scatter_reduce_(0, pixel, key, reduce="amin", include_self=True)
        win = torch.nonzero(best[pixel] == key)[:, 0]
        pw = pixel[win]
        face_index = torch.full((B * H * W,), -1, dtype=torch.long)
        face_index[pw] = g["face"][face[win]]
        bary_map = torch.zeros(B * H * W, 3, dtype=pix.dtype)
        bary_map[pw] = bary[win].to(pix.dtype)
        zbuf = torch.full((B * H * W,), float("inf"), dtype=pix.dtype)
        zbuf[pw] = z[win].to(pix.dtype)
    return face_index.view(B, H, W), bary_map.view(B, H, W, 3), zbuf.view(B, H, W)


def _front_hits(
    pix: Tensor,
    depth: Tensor,
    faces: Tensor,
    q: Tensor,
    near: float = 1e-4,
    setup: dict[str, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Front-face hits of the rays through pixel points q (B, R, 2): per hit (ray id b * R + r,
    depth, face index)."""
    B, R = q.shape[:2]
    g = setup if setup is not None else _face_setup(pix, depth, faces, near)
    body = g["body"]
    counts = torch.bincount(body, minlength=B)
    pos = torch.arange(body.numel()) - (torch.cumsum(counts, 0) - counts)[body]
    table = torch.full((B, max(int(counts.max()), 1) if body.numel() else 1), -1, dtype=torch.long)
    table[body, pos] = torch.arange(body.numel())  # (B, Fmax) compact face ids, -1 padding
    t = table.clamp_min(0)
    lo, hi = g["lo"][t], g["hi"][t]  # (B, Fmax, 2)
    qf = q.float()
    cand = (
        (table >= 0)[:, None]
        & (qf[:, :, None, 0] >= lo[:, None, :, 0])
        & (qf[:, :, None, 0] <= hi[:, None, :, 0])
        & (qf[:, :, None, 1] >= lo[:, None, :, 1])
        & (qf[:, :, None, 1] <= hi[:, None, :, 1])
    )  # (B, R, Fmax)
    b, r, j = torch.nonzero(cand, as_tuple=True)
    k = table[b, j]
    inside, z, _ = _inside(g["coef"][k], qf[b, r, 0], qf[b, r, 1])
    return (b * R + r)[inside], z[inside], g["face"][k[inside]]


# Parts (0 head, 1 torso, 2/3 left/right arm, 4/5 left/right leg) a COCO-17 keypoint belongs to.
KEYPOINT_PARTS: tuple[tuple[int, ...], ...] = (
    (0,), (0,), (0,), (0,), (0,),  # nose, eyes, ears
    (1, 2), (1, 3),  # shoulders
    (2,), (3,), (2,), (3,),  # elbows, wrists
    (1, 4), (1, 5),  # hips
    (4,), (5,), (4,), (5,),  # knees, ankles
)  # fmt: skip


def keypoint_visibility(
    joints: Tensor,
    pix: Tensor,
    vertices: Tensor,
    vpix: Tensor,
    faces: Tensor,
    face_parts: Tensor,
    K: Tensor,
    size: tuple[int, int],
    radius_factor: float = 2.5,
    min_dist: float = 0.05,
    setup: dict[str, Tensor] | None = None,
) -> Tensor:
    """Clean COCO visibility (B, 17) long in {0, 1, 2} (rule in the module docstring).

    joints (B, 17, 3) camera frame, pix (B, 17, 2) their projections, vertices (B, N, 3) camera
    frame, vpix (B, N, 2) vertex projections, faces (F, 3), face_parts (F,) part ids 0..5,
    K (B, 3, 3), size (H, W); ``setup``: a ``_face_setup`` of (vpix, depths, faces) to reuse.
    """
    H, W = size
    B, J = joints.shape[:2]
    if J != len(KEYPOINT_PARTS):
        raise ValueError(
            f"joints: expected (B, {len(KEYPOINT_PARTS)}, 3) COCO-17 keypoints, got {tuple(joints.shape)}"
        )
    zk = joints[..., 2]
    inside = (pix[..., 0] >= 0) & (pix[..., 0] < W) & (pix[..., 1] >= 0) & (pix[..., 1] < H) & (zk > 1e-3)
    q = torch.floor(pix) + 0.5
    q = torch.where(inside[..., None], q, torch.full_like(q, -1e6))
    ray, z, f = _front_hits(vpix, vertices[..., 2], faces, q, setup=setup)
    z = z.to(joints.dtype)
    nrays = B * J
    own = torch.zeros(J, 6, dtype=torch.bool)
    for k, parts in enumerate(KEYPOINT_PARTS):
        own[k, list(parts)] = True
    kid = ray % J
    in_front = z < zk.reshape(-1)[ray] - 5e-3
    other = ~own[kid, face_parts.to(torch.long)[f]]
    occluder = torch.zeros(nrays, dtype=torch.bool)
    occluder[ray[in_front & other]] = True
    first = torch.full((nrays,), float("inf"), dtype=joints.dtype)
    first.scatter_reduce_(0, ray, z, reduce="amin", include_self=True)
    first = first.view(B, J)
    # 3D point of the first hit, its distance to the keypoint, and the local body radius
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    zf = torch.where(torch.isfinite(first), first, zk)
    hit = torch.stack([(q[..., 0] - cx) / fx * zf, (q[..., 1] - cy) / fy * zf, zf], -1)
    dist = (hit - joints).norm(dim=-1)
    radius = torch.cdist(joints, vertices).amin(-1)
    tol = torch.clamp(radius_factor * radius, min=min_dist)
    near_enough = ~torch.isfinite(first) | (dist <= tol) | (first >= zk - 5e-3)
    visible = ~occluder.view(B, J) & near_enough
    v = torch.where(visible, 2, 1)
    return torch.where(inside, v, torch.zeros_like(v)).long()


# ----------------------------------------------------------------------------------------------
# Camera placement, noise
# ----------------------------------------------------------------------------------------------


def _place(vertices: Tensor, f: Tensor, size: int, margin: Tensor, fill: Tensor, offset: Tensor) -> Tensor:
    """Translation (B, 3) placing root-centred camera-frame vertices (B, N, 3) in a size x size
    image with focal f (B,) and principal point at the centre (see the module docstring).

    Fixed-point iterations on every 8th vertex set the depth (box size) and the lateral offset
    (box position); a final pass on all vertices moves the body away until the grown box fits.
    """
    c = size / 2.0
    target = fill * size / margin  # tight box's longer side, pixels
    sub = vertices[:, ::8]
    ext = (sub[..., :2].amax(1) - sub[..., :2].amin(1)).amax(-1)
    tz = f * ext / target + (-sub[..., 2].amin(1)).clamp_min(0)
    t = torch.stack([torch.zeros_like(tz), torch.zeros_like(tz), tz], -1)

    for _ in range(4):
        lo, hi = _image_box(sub, t, f, c)
        wh = hi - lo
        t[:, 2] = t[:, 2] * wh.amax(-1) / target
        lo, hi = _image_box(sub, t, f, c)
        wh = hi - lo
        slack = ((size - margin[:, None] * wh) / 2).clamp_min(0)
        t[:, :2] = t[:, :2] + (c + offset * slack - (lo + hi) / 2) * t[:, 2:3] / f[:, None]
    # safety on the full mesh: the grown box must lie inside the image
    return _move_inside(vertices, t, f, size, margin, torch.zeros_like(tz), growth=1.02, rounds=20)


def _image_box(v: Tensor, t: Tensor, f: Tensor, c: float) -> tuple[Tensor, Tensor]:
    """Pixel box (lo, hi) (B, 2) of vertices (B, N, 3) moved by t (B, 3), focal f (B,), centre c."""
    P = v + t[:, None]
    uv = f[:, None, None] * P[..., :2] / P[..., 2:].clamp_min(1e-3) + c
    return uv.amin(1), uv.amax(1)


def _move_inside(
    vertices: Tensor, t: Tensor, f: Tensor, size: int, margin: Tensor, zref: Tensor, growth: float, rounds: int
) -> Tensor:
    """Move the bodies whose grown box (``margin`` x the vertices' box) leaves the image away from
    the camera (their distance zref + t_z times ``growth`` per round) and towards the image centre,
    for up to ``rounds`` rounds; zref (B,): the depth of the reference point that t_z offsets."""
    c = size / 2.0
    for _ in range(rounds):
        lo, hi = _image_box(vertices, t, f, c)
        centre, half = (lo + hi) / 2, margin[:, None] * (hi - lo) / 2
        out = ((centre - half < -0.5) | (centre + half > size + 0.5)).any(-1)
        if not bool(out.any()):
            break
        t[:, 2] = torch.where(out, (t[:, 2] + zref) * growth - zref, t[:, 2])
        shift = (c - centre) * 0.1 * out[:, None]
        t[:, :2] = t[:, :2] + shift * (t[:, 2:3] + zref[:, None]) / f[:, None]
    return t


def _place_wide(
    vertices: Tensor, f: Tensor, size: int, margin: Tensor, fill: Tensor, offset: Tensor, min_depth: float
) -> Tensor:
    """``_place`` for the wide camera, robust to strong perspective: the framed vertices (B, N, 3)
    may span more depth than their distance to the camera (close-ups, pitched bodies).

    The fixed-point step scales the distance of the vertices' mean depth (not the root's) by the
    box ratio, damped to [0.5, 2] per step, and never brings a framed vertex nearer than
    ``min_depth`` metres; the lateral step uses that mean depth too. The final pass on all the
    framed vertices moves the body away until the grown box fits, as in ``_place``.
    """
    c = size / 2.0
    target = fill * size / margin
    sub = vertices[:, ::8]
    zbar = sub[..., 2].mean(1)
    floor = min_depth - sub[..., 2].amin(1)  # smallest root depth keeping every framed vertex in front
    ext = (sub[..., :2].amax(1) - sub[..., :2].amin(1)).amax(-1)
    tz = torch.maximum(f * ext / target - zbar, floor)
    t = torch.stack([torch.zeros_like(tz), torch.zeros_like(tz), tz], -1)

    for _ in range(8):
        lo, hi = _image_box(sub, t, f, c)
        ratio = ((hi - lo).amax(-1) / target).clamp(0.5, 2.0)
        t[:, 2] = torch.maximum((t[:, 2] + zbar) * ratio - zbar, floor)
        lo, hi = _image_box(sub, t, f, c)
        wh = hi - lo
        slack = ((size - margin[:, None] * wh) / 2).clamp_min(0)
        t[:, :2] = t[:, :2] + (c + offset * slack - (lo + hi) / 2) * (t[:, 2:3] + zbar[:, None]) / f[:, None]
    # safety on all the framed vertices: the grown box must lie inside the image
    return _move_inside(vertices, t, f, size, margin, zbar, growth=1.03, rounds=40)


def _mask_noise(labels: Tensor, u: Tensor, radius: int, prob: float) -> Tensor:
    """Move part boundaries by ``radius`` px in random blocks: labels (B, H, W) uint8, u (B, 2, h, w)
    block uniforms (u[:, 0] < prob: block active; u[:, 1] < 0.5: dilate (max-pool) else erode)."""
    if radius <= 0 or prob <= 0:
        return labels
    B, H, W = labels.shape
    L = labels.float()[:, None]
    k = 2 * radius + 1
    mx = Fnn.max_pool2d(L, k, stride=1, padding=radius)
    mn = -Fnn.max_pool2d(-L, k, stride=1, padding=radius)
    field = Fnn.interpolate(u, size=(H, W), mode="nearest")
    active = field[:, :1] < prob
    dilate = field[:, 1:2] < 0.5
    out = torch.where(active & dilate, mx, torch.where(active & ~dilate, mn, L))
    return out[:, 0].to(torch.uint8)


def _bbox_from_mask(mask: Tensor) -> Tensor:
    """(B, H, W) labels -> (B, 4) float64 (x, y, w, h) covering the labelled pixels."""
    B, H, W = mask.shape
    fg = mask > 0
    cols = fg.any(1)
    rows = fg.any(2)
    ar_w = torch.arange(W)
    ar_h = torch.arange(H)
    x0 = torch.where(cols, ar_w, W).amin(1)
    x1 = torch.where(cols, ar_w, -1).amax(1)
    y0 = torch.where(rows, ar_h, H).amin(1)
    y1 = torch.where(rows, ar_h, -1).amax(1)
    box = torch.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], 1).double()
    empty = ~fg.flatten(1).any(1)
    return torch.where(empty[:, None], torch.zeros_like(box), box)


def _png_bytes(image: np.ndarray, level: int) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", compress_level=level)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------


def _framing_sets(model: torch.nn.Module) -> tuple[Tensor, int]:
    """Vertices the wide camera frames, per ``FRAMINGS`` entry: (len(FRAMINGS), N) bool, and the
    index of an always-framed anchor vertex (a head vertex).

    By each vertex's dominant bone: "full" every vertex; "knees" all but the shins, feet and
    toes (the frame ends near the knees); "waist" the head part plus spine01..spine03,
    clavicles, shoulders and upper arms (the frame ends near the waist; hands may fall outside).
    """
    names = dominant_bone_names(model.raw)
    parts = model.vertex_parts
    lower = torch.tensor([any(k in nm for k in ("lowerleg", "foot", "toe")) for nm in names])
    upper = torch.tensor(
        [
            nm in ("spine01", "spine02", "spine03") or nm.startswith(("clavicle", "shoulder", "upperarm"))
            for nm in names
        ]
    )
    full = torch.ones(len(names), dtype=torch.bool)
    waist = upper | (parts == 0)
    anchor = int(torch.nonzero(parts == 0)[0, 0])  # any head vertex: framed in every framing
    return torch.stack([full, ~lower, waist]), anchor


class _World:
    """Model, samplers and constants shared by the chunks of one run."""

    def __init__(self, config: SynthConfig) -> None:
        import everybody as eb

        self.config = config
        self.model = eb.body.load("anny")
        self.shapes = ShapeSampler(self.model, config.shape_config())
        self.wide = config.poses == "wide"
        sampler = WidePoseSampler if self.wide else PoseSampler
        self.poses = sampler(self.model, config.pose_config())
        self.shading = config.shading_config()
        self.faces = self.model.faces
        self.face_parts = self.model.face_parts
        self.lut = torch.cat([torch.zeros(1, dtype=torch.long), self.face_parts.long() + 1])
        if self.wide:
            self.framed, self.anchor = _framing_sets(self.model)
            self.occluders = config.wide.occluder_config()

    def chunk(self, split: str, seed: int, start: int) -> dict[str, Any]:
        """Compute items [start, start + batch_size) of a split (all of them, see the docstring)."""
        cfg = self.config
        S = cfg.image_size
        B = cfg.batch_size
        rng = _Streams([item_seed(seed, split, start + i) for i in range(B)])
        allb = rng.all()
        m = self.model
        view_R, view_ang = sample_view(rng.uniform(allb, (NUM_VIEW_UNIFORMS,)), self.poses.config)
        shape, anthro = sample_shapes(
            self.shapes, rng.uniform, B, cfg.bmi_range(split), SHAPE_CANDIDATES[split]
        )
        pose, family, out0, rounds, normals = sample_poses(self.poses, shape, view_R, rng.uniform)
        # camera and placement
        framing = torch.zeros(B, dtype=torch.long)
        if self.wide:
            w = cfg.wide
            uc = rng.uniform(allb, (_NUM_WIDE_CAMERA_UNIFORMS,))
            lf0, lf1 = math.log(w.focal_range[0]), math.log(w.focal_range[1])
            f = torch.exp(lf0 + (lf1 - lf0) * uc[:, 0]) * (S / 256.0)
            margin = w.box_margin_range[0] + (w.box_margin_range[1] - w.box_margin_range[0]) * uc[:, 1]
            fill = w.fill_range[0] + (w.fill_range[1] - w.fill_range[0]) * uc[:, 2]
            fw = torch.tensor(w.framing_probs, dtype=torch.float64)
            cdf = (fw.cumsum(0) / fw.sum()).to(uc.dtype)
            framing = torch.searchsorted(cdf, uc[:, 5].contiguous(), right=True).clamp_max(len(FRAMINGS) - 1)
            # place the framed vertices (the others replaced by an always-framed anchor vertex)
            keep = self.framed[framing]  # (B, N)
            v0 = out0.vertices
            framed_v = torch.where(keep[..., None], v0, v0[:, self.anchor : self.anchor + 1])
            transl = _place_wide(framed_v, f, S, margin, fill, 2 * uc[:, 3:5] - 1, w.min_depth_m)
            # no vertex behind (or grazing) the camera: move the body away where needed
            near = (v0[..., 2] + transl[:, None, 2]).amin(1)
            transl[:, 2] = transl[:, 2] + (w.min_depth_m - near).clamp_min(0)
            u_occ = rng.uniform(allb, (NUM_OCCLUDER_UNIFORMS,))
        else:
            uc = rng.uniform(allb, (_NUM_CAMERA_UNIFORMS,))
            f = (cfg.focal_range[0] + (cfg.focal_range[1] - cfg.focal_range[0]) * uc[:, 0]) * (S / 256.0)
            margin = cfg.box_margin_range[0] + (cfg.box_margin_range[1] - cfg.box_margin_range[0]) * uc[:, 1]
            fill = cfg.fill_range[0] + (cfg.fill_range[1] - cfg.fill_range[0]) * uc[:, 2]
            transl = _place(out0.vertices, f, S, margin, fill, 2 * uc[:, 3:5] - 1)
        K = torch.zeros(B, 3, 3)
        K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, S / 2.0, S / 2.0, 1.0
        # the posed mesh moved by transl: exactly what ``m(pose, shape, transl)`` computes (vertices
        # + transl, then the model's COCO regressor), without a second skinning pass
        verts = out0.vertices + transl[:, None, :]
        reg = getattr(m, "coco_regressor", None)
        if reg is not None:
            joints = torch.einsum("kn,bnc->bkc", reg, verts)
        else:  # pragma: no cover - other adapters
            with torch.no_grad():
                joints = m(pose, shape, transl).joints
        from everybody.render import project_perspective

        vpix, vdepth = project_perspective(verts, K)
        setup = _face_setup(vpix, vdepth, self.faces)
        if cfg.rasterizer == "fast":
            face_index, bary, _ = fast_rasterize(vpix, vdepth, self.faces, (S, S), setup=setup)
        else:
            from everybody.render import rasterize

            face_index, bary, _ = rasterize(vpix, vdepth, self.faces, (S, S))
        labels = self.lut[face_index + 1].to(torch.uint8)
        jpix, _ = project_perspective(joints, K)
        vis = keypoint_visibility(
            joints, jpix, verts, vpix, self.faces, self.face_parts, K, (S, S),
            cfg.occlusion_radius_factor, cfg.occlusion_min_m, setup,
        )  # fmt: skip
        occ_mask = occ_rgb = None
        occ_count = torch.zeros(B, dtype=torch.long)
        if self.wide:
            # occluders: covered pixels leave the mask, covered visible keypoints become v = 1
            body = labels > 0
            occ_mask, occ_rgb, occ_count = sample_occluders(
                u_occ, body, _bbox_from_mask(labels), S, self.occluders
            )
            labels = torch.where(occ_mask, torch.zeros_like(labels), labels)
            q = torch.floor(jpix).long()
            inimg = vis > 0
            qi, qj = q[..., 1].clamp(0, S - 1), q[..., 0].clamp(0, S - 1)
            hidden = occ_mask[torch.arange(B)[:, None], qi, qj] & inimg
            vis = torch.where(hidden & (vis == 2), torch.ones_like(vis), vis)
        clean_kp = torch.cat([jpix, vis[..., None].to(jpix.dtype)], -1)
        # annotation noise (drawn even when clean, so clean and noisy runs share bodies and images)
        blk = cfg.mask_noise_block
        u_mask = rng.uniform(allb, (2, math.ceil(S / blk), math.ceil(S / blk)))
        u_jit = rng.normal(allb, (17, 2))
        u_drop = rng.uniform(allb, (17,))
        clean_box = _bbox_from_mask(labels)
        if cfg.clean:
            mask, kp = labels, clean_kp.clone()
        else:
            mask = _mask_noise(labels, u_mask, cfg.mask_noise, cfg.mask_noise_prob)
            side = clean_box[:, 2:].amax(-1).to(jpix.dtype)
            xy = jpix + u_jit * (cfg.kp_jitter * side)[:, None, None]
            inimg = (xy[..., 0] >= 0) & (xy[..., 0] < S) & (xy[..., 1] >= 0) & (xy[..., 1] < S)
            v = torch.where((u_drop < cfg.kp_drop) | ~inimg, torch.zeros_like(vis), vis)
            kp = torch.cat([xy, v[..., None].to(xy.dtype)], -1)
        # appearance
        image = None
        if cfg.images:
            app = sample_appearance(rng.uniform(allb, (NUM_APPEARANCE_UNIFORMS,)), self.shading)
            noise = rng.uniform(allb, (S, S, 3)) if self.shading.pixel_noise > 0 else None
            image = shade(
                face_index, bary, verts, self.faces, self.model.vertex_parts, K, app, noise,
                self.shading.pixel_noise, normals,
            )  # fmt: skip
            if occ_mask is not None and occ_rgb is not None:
                rgb = occ_rgb
                if noise is not None:
                    rgb = rgb + (noise.to(rgb.dtype) - 0.5) * (2 * 3**0.5 * self.shading.pixel_noise)
                rgb = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8)
                image = torch.where(occ_mask[..., None], rgb, image)
        box = _bbox_from_mask(mask)
        return {
            "pose": pose, "shape": shape, "transl": transl, "K": K, "family": family, "rounds": rounds,
            "view": view_ang, "anthro": anthro, "vertices": verts, "joints": joints,
            "rest_vertices": out0.rest_vertices, "labels": labels, "mask": mask, "image": image,
            "keypoints": kp, "keypoints_clean": clean_kp, "bbox": box, "framing": framing,
            "occluder_mask": occ_mask, "occluders": occ_count,
        }  # fmt: skip


def _check_meta(root: Path, meta: dict[str, Any]) -> None:
    import json

    from everybody.io_utils import atomic_write_json

    path = root / META_FILE
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: cannot read the generator record: {e}") from None
        for key in ("generator", "split", "seed", "body_model"):
            if old.get(key) != meta[key]:
                raise ValueError(
                    f"{path}: {key}: this directory was generated with {key}={old.get(key)!r}, "
                    f"not {meta[key]!r}; use another output directory"
                )
        old_cfg = old.get("config") or {}
        diff = sorted(
            k for k in set(old_cfg) | set(meta["config"]) if old_cfg.get(k) != meta["config"].get(k)
        )
        if diff:
            was = ", ".join(f"{k}={old_cfg.get(k)!r}" for k in diff)
            raise ValueError(
                f"{path}: config: this directory was generated with {was}; "
                "use the same settings or another output directory"
            )
    else:
        atomic_write_json(path, meta, indent=1)


def generate(
    out_dir: str | Path,
    split: str = "train",
    n: int = 100,
    seed: int = 0,
    config: SynthConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Generate (or complete) ``n`` items of ``split`` in ``out_dir`` (FORMAT.md layout).

    Returns a summary: split, n, seed, written (items written by this call), skipped (already
    present), seconds, items_per_second, bmi (min/mean/max of the items written), families
    (counts), mean pose rounds, out_dir. Raises ValueError for a bad split/n or a directory made
    with other settings.
    """
    from everybody.data.dataset import DatasetWriter

    cfg = config or SynthConfig()
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    import everybody as eb

    model = eb.body.load("anny")
    world: _World | None = None  # built on the first chunk that has work to do
    wide = cfg.poses == "wide"
    families = WIDE_FAMILIES if wide else FAMILIES

    meta = {
        "generator": "everybody.data.synth/v1",
        "split": split,
        "seed": int(seed),
        "body_model": model.id,
        "config": cfg.to_json(),
    }
    _check_meta(root, meta)
    writer = DatasetWriter(root)
    done = writer.done_stems()
    S = cfg.image_size
    B = cfg.batch_size
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"synth {split}", unit="item")
        bar.update(sum(1 for i in range(n) if f"{split}_{i:06d}" in done))
    prev_threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    written, skipped = 0, 0
    bmis: list[float] = []
    fam_counts = dict.fromkeys((*families, "fallback"), 0)
    framing_counts = dict.fromkeys(FRAMINGS, 0)
    occluded_items = 0
    rounds_sum = 0
    try:
        for start in range(0, n, B):
            todo = [i for i in range(start, min(start + B, n)) if f"{split}_{i:06d}" not in done]
            skipped += min(start + B, n) - start - len(todo)
            if not todo:
                continue
            if world is None:
                world = _World(cfg)
            res = world.chunk(split, seed, start)
            for i in todo:
                j = i - start
                stem = f"{split}_{i:06d}"
                gt = None
                a = {k: float(v[j]) for k, v in res["anthro"].items()}
                fam = int(res["family"][j])
                fam_name = families[fam] if fam >= 0 else "fallback"
                if split != "pool":
                    params = model.params_to_json(res["pose"][j], res["shape"][j], res["transl"][j])
                    params["K"] = res["K"][j].tolist()
                    params["synth"] = {
                        "split": split,
                        "index": i,
                        "seed": int(seed),
                        "pose_family": fam_name,
                        "pose_rounds": int(res["rounds"][j]),
                        "view_deg": {
                            k: float(x)
                            for k, x in zip(("yaw", "pitch", "roll"), res["view"][j].tolist(), strict=True)
                        },
                    }
                    if wide:
                        params["synth"]["poses"] = "wide"
                        params["synth"]["framing"] = FRAMINGS[int(res["framing"][j])]
                        params["synth"]["occluders"] = int(res["occluders"][j])
                    gt = {
                        "joints3d": res["joints"][j],
                        "vertices": res["vertices"][j],
                        "rest_vertices": res["rest_vertices"][j],
                        "body_model": model.id,
                        "params": params,
                        "K": res["K"][j],
                        "anthropometry": a,
                        "extra": {"keypoints2d_clean": res["keypoints_clean"][j].float().numpy()},
                    }
                    if wide:
                        gt["extra"]["occluder_mask"] = res["occluder_mask"][j].numpy().astype(np.uint8)
                image = None
                if res["image"] is not None:
                    image = _png_bytes(res["image"][j].numpy(), cfg.png_compress_level)
                writer.add(
                    stem,
                    keypoints=res["keypoints"][j].double().numpy(),
                    bbox=res["bbox"][j].numpy(),
                    width=S,
                    height=S,
                    K=res["K"][j].numpy(),
                    image=image,
                    mask=res["mask"][j].numpy(),
                    gt=gt,
                )
                written += 1
                bmis.append(a["bmi"])
                fam_counts[fam_name] += 1
                if wide:
                    framing_counts[FRAMINGS[int(res["framing"][j])]] += 1
                    occluded_items += int(res["occluders"][j] > 0)
                rounds_sum += int(res["rounds"][j])
            writer.flush()
            if bar is not None:
                bar.update(len(todo))
    finally:
        torch.set_num_threads(prev_threads)
        if bar is not None:
            bar.close()
    writer.close()
    secs = time.perf_counter() - t0
    extra: dict[str, Any] = {}
    if wide:
        extra = {"poses": "wide", "framing": framing_counts, "occluded_items": occluded_items}
    return {
        "split": split,
        "n": n,
        "seed": int(seed),
        "written": written,
        "skipped": skipped,
        "seconds": round(secs, 3),
        "items_per_second": round(written / secs, 3) if written else 0.0,
        "bmi": {"min": min(bmis), "mean": sum(bmis) / len(bmis), "max": max(bmis)} if bmis else None,
        "families": fam_counts,
        "pose_rounds_mean": rounds_sum / written if written else 0.0,
        "out_dir": str(root),
        **extra,
    }
