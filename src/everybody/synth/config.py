"""Every option of the synthetic world (``SynthConfig``; ``WideConfig`` for ``poses="wide"``)
and the names of its splits, pose distributions and framings.

``SynthConfig.to_json`` is the ``synth.json`` record of a dataset: a rerun into a directory
must match it (``generate``). The sub-configs of the samplers (``ShapeConfig``, ``PoseConfig``,
``ShadingConfig``, ``OccluderConfig``) are derived from it, never stored.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from everybody.synth.occluders import OccluderConfig
from everybody.synth.poses import FAMILIES, PoseConfig
from everybody.synth.poses_wide import WIDE_FAMILIES, WIDE_FAMILY_WEIGHTS
from everybody.synth.shading import ShadingConfig
from everybody.synth.shapes import ShapeConfig

__all__ = [
    "SPLITS",
    "POSE_DISTRIBUTIONS",
    "FRAMINGS",
    "SHAPE_CANDIDATES",
    "WideConfig",
    "SynthConfig",
]

SPLITS: tuple[str, ...] = ("train", "standard", "obese", "pool")
# Candidate bodies per rejection round, by split (about 1 / acceptance rate; part of the streams' layout).
SHAPE_CANDIDATES: dict[str, int] = {"train": 1, "standard": 1, "obese": 6, "pool": 1}
POSE_DISTRIBUTIONS: tuple[str, ...] = ("standard", "wide")
FRAMINGS: tuple[str, ...] = ("full", "knees", "waist")  # wide world: what the camera frames
# SynthConfig fields that ``poses="wide"`` replaces by WideConfig's (left out of its synth.json)
_WIDE_REPLACES = ("family_weights", "pitch_max", "roll_max", "pose_max_rounds", "focal_range",
                  "box_margin_range", "fill_range")  # fmt: skip


@dataclass
class WideConfig:
    """The wide world's pose, view and camera distribution (``SynthConfig(poses="wide")``; see
    "Wide world" in the ``everybody.synth`` docstring). Angles in degrees, lengths in metres, pixels at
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
        _check_camera_ranges(self, bad)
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
    occlusion_radius_factor: float = 2.5  # see ``visibility``
    occlusion_min_m: float = 0.05
    # appearance (shading.py)
    images: bool = True  # write images/ (RGB)
    ambient: tuple[float, float] = (0.25, 0.5)  # ambient light fraction range
    clothing_prob: float = 0.8  # shirt / trousers colours (else skin everywhere)
    gradient_prob: float = 0.7  # gradient background (else plain)
    pixel_noise: float = 0.01  # std of the additive pixel noise (colours in [0, 1])
    png_compress_level: int = 1  # zlib level of the RGB PNGs (deterministic)
    # renderer: "fast" (everybody.render.front.rasterize_front: float32 front faces, the sampling and
    # depth rules of everybody.render.rasterize) or "exact" (everybody.render.rasterize, float64, two-sided)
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
        _check_camera_ranges(self, bad)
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
        """The pose sampler's settings: the family mix, view tilt and rejection rounds come from
        ``wide`` for the wide world, from this config otherwise."""
        wide = self.poses == "wide"
        src: Any = self.wide if wide else self
        return PoseConfig(
            family_weights=tuple(src.family_weights),
            yaw_range=tuple(self.yaw_range),
            pitch_max=src.pitch_max,
            roll_max=src.roll_max,
            penetration_tol_m=self.penetration_tol_m,
            min_penetrating_points=self.min_penetrating_points,
            max_rounds=src.pose_max_rounds,
            families=WIDE_FAMILIES if wide else FAMILIES,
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


def _check_camera_ranges(cfg: Any, bad: Callable[[str, str], ValueError]) -> None:
    """The camera ranges both configs share: focal, box margin and fill ranges are 0 < lo <= hi, the
    margin grows the box (>= 1) and the fill is a fraction (<= 1); ``bad`` builds the error."""
    for name in ("focal_range", "box_margin_range", "fill_range"):
        lo, hi = getattr(cfg, name)
        if not 0 < lo <= hi:
            raise bad(name, "expected 0 < lo <= hi")
    if cfg.box_margin_range[0] < 1.0:
        raise bad("box_margin_range", "expected a margin >= 1")
    if cfg.fill_range[1] > 1.0:
        raise bad("fill_range", "expected fractions <= 1")
