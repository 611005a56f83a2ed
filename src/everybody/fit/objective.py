"""The fitting objective shared by the Q-step (mesh parameters) and the P-step (network weights).

Theta = (pose (B, 22, 3) axis-angle, shape (B, S), transl (B, 3) metres in the dataset
camera's OpenCV frame). Keypoints are compared in the dataset's pixels; part masks in a
square crop around the person (``Targets.crop_size`` px) where the soft renderer runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from everybody import losses
from everybody.body.base import BodyModel
from everybody.camera import project
from everybody.priors import AnnyPosePrior, AnnyShapePrior
from everybody.render import SoftRenderConfig, soft_part_masks

UPRIGHT_TOLERANCE = math.radians(10.0)
# Limb joints (Anny's and SMPL's names) and the COCO-17 keypoints below them in their chain.
_LIMB_KEYPOINTS: dict[str, tuple[int, ...]] = {
    "upperleg01.L": (13, 15), "lowerleg01.L": (15,), "upperleg01.R": (14, 16), "lowerleg01.R": (16,),
    "upperarm01.L": (7, 9), "lowerarm01.L": (9,), "upperarm01.R": (8, 10), "lowerarm01.R": (10,),
    "left_hip": (13, 15), "left_knee": (15,), "right_hip": (14, 16), "right_knee": (16,),
    "left_shoulder": (7, 9), "left_elbow": (9,), "right_shoulder": (8, 10), "right_elbow": (10,),
}  # fmt: skip


def limb_chains(joint_names: list[str]) -> list[tuple[int, list[int]]]:
    """(joint index, COCO-17 keypoints below it) for the body's limb joints (``_LIMB_KEYPOINTS``)."""
    return [(i, list(_LIMB_KEYPOINTS[n])) for i, n in enumerate(joint_names) if n in _LIMB_KEYPOINTS]


@dataclass
class Targets:
    """2D evidence for a batch of B people.

    keypoints: (B, 17, 3) [x, y, w] image pixels, w > 0 where labelled.
    K: (B, 3, 3) image intrinsics; K_crop: (B, 3, 3) intrinsics of the mask crop.
    masks: (B, 6, S, S) part masks in the crop (or (B, 1, S, S) silhouettes), float in {0, 1}.
    present: (B, 6) parts annotated; has_mask: (B,) whether a mask exists at all.
    valid: (B, 1, S, S) 1 where the mask crop's pixel lies inside the image, 0 outside: a
    person cut by the frame has unknown pixels there, which L_shape leaves out (None = all valid).
    hips_unseen, legs_unseen: (B,) bool, no hip (no knee and no ankle) keypoint labelled, as in
    a portrait: the torso's lean towards the camera and the legs' length are then unobservable,
    and the objective adds the ``upright`` and ``unseen_shape`` priors for those items.
    silhouette, fg: in a batch that mixes part masks and silhouettes, (B,) bool marks the
    silhouette items and (B, 1, S, S) holds every item's foreground; those items are scored
    against ``fg`` (None otherwise).
    proxy: (B, C, R, R) regressor input; boxes: (B, 3) crop boxes (cx, cy, size) in pixels.
    pixel_scale: (B,) fitting pixels per image pixel (None = 1). Large images are fitted in
    pixels scaled so that the crop box is at most ``FIT_BOX_PX``, so the keypoint term
    (Geman-McClure in pixels) weighs the same against the priors and L_shape at any resolution;
    ``keypoints``, ``K`` and ``boxes`` are in those pixels, ``image_K()`` is the image's own K.
    """

    keypoints: torch.Tensor
    K: torch.Tensor
    boxes: torch.Tensor
    proxy: torch.Tensor
    K_crop: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    present: torch.Tensor | None = None
    has_mask: torch.Tensor | None = None
    silhouette: torch.Tensor | None = None
    fg: torch.Tensor | None = None
    pixel_scale: torch.Tensor | None = None
    valid: torch.Tensor | None = None
    hips_unseen: torch.Tensor | None = None
    legs_unseen: torch.Tensor | None = None

    def image_K(self) -> torch.Tensor:
        """(B, 3, 3) intrinsics in the image's own pixels (``K`` undone by ``pixel_scale``)."""
        if self.pixel_scale is None:
            return self.K
        inv = torch.ones_like(self.K[:, :, 0])
        inv[:, :2] = 1.0 / self.pixel_scale[:, None]
        return self.K * inv[:, :, None]

    @property
    def batch_size(self) -> int:
        return self.keypoints.shape[0]

    def select(self, index: torch.Tensor) -> Targets:
        """The items ``index`` (a (M,) long tensor; repeats allowed) as a batch of M."""
        B = self.batch_size
        kw = {k: (v.index_select(0, index.to(v.device)) if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == B
                  else v) for k, v in self.__dict__.items()}  # fmt: skip
        return Targets(**kw)

    def to(self, device: torch.device | str) -> Targets:
        kw = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.__dict__.items()}
        return Targets(**kw)


@dataclass
class LossWeights:
    """Relative weights of the objective's terms (tuned on a validation seed, see README)."""

    keypoints: float = 1.0
    shape: float = 2000.0
    pose_prior: float = 30.0
    shape_prior: float = 10.0
    theta: float = 30.0
    cam_scale: float = 1.0
    upright: float = 3000.0  # items without hips: torso pitch beyond UPRIGHT_TOLERANCE, radians^2
    unseen_shape: float = 10.0  # items without legs: the phenotypes held at the prior's mean
    # limb joints no keypoint constrains: rotation held at the A-pose, radians^2. Off: on the wide
    # validation split (seed 204) weights 10 / 50 gave PA-MPJPE 61.6 / 62.2 mm against 61.9 (noise)
    unseen_pose: float = 0.0


@dataclass
class RenderSettings:
    """How L_shape renders (the crop resolution is in ``Targets``): ``soft`` the soft rasteriser's
    settings (``render.SoftRenderConfig``: blur sigma, depth temperature gamma, ...; the fit's
    presets narrow the blur, ``fit.config.PRESETS``); ``surface_offsets``: render a decimated
    loss mesh moved onto the full surface (``BodyModel.render_vertices``)."""

    soft: SoftRenderConfig = field(default_factory=SoftRenderConfig)
    surface_offsets: bool = True


@dataclass
class Objective:
    """Evaluates L_2D + priors (+ L_shape) for Theta against ``Targets``; returns per-item terms.

    ``pose_prior`` ((B, J, 3) pose -> (B,)) and ``shape_prior`` ((B, S) shape -> (B,), with a
    ``mean`` (S',) buffer of its mean shape) are injected for the body model in use; None gives
    Anny's (``AnnyPosePrior``, ``AnnyShapePrior``). SMPL's are in ``everybody.priors_smpl``;
    ``fit.setup.load_fit_models`` loads the body and priors a ``FitConfig`` names. ``weights`` and
    ``render`` default to the dataclasses' own defaults; a fit takes them from its ``FitConfig``.
    """

    body: BodyModel
    weights: LossWeights = field(default_factory=LossWeights)
    render: RenderSettings = field(default_factory=RenderSettings)
    kp_sigma: float = 100.0
    pose_prior: torch.nn.Module | None = None
    shape_prior: torch.nn.Module | None = None

    def __post_init__(self) -> None:
        ref = self.body.faces
        self.pose_prior = (self.pose_prior if self.pose_prior is not None else AnnyPosePrior()).to(ref.device)
        self.shape_prior = (self.shape_prior if self.shape_prior is not None else AnnyShapePrior()).to(ref.device)
        self._limb_chains = limb_chains(list(getattr(self.body, "joint_names", ())))

    def terms(
        self,
        pose: torch.Tensor,
        shape: torch.Tensor,
        transl: torch.Tensor,
        targets: Targets,
        use_shape_loss: bool,
        rotmat: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-item (B,) unweighted terms: keypoints, pose_prior, shape_prior [, shape]. ``rotmat``:
        the pose's rotation matrices when known (``BodyModel.forward``)."""
        out = self.body(pose, shape, transl) if rotmat is None else self.body(pose, shape, transl, rotmat=rotmat)
        pix, _ = project(out.joints, targets.K)
        terms = {
            "keypoints": losses.keypoint_loss(pix, targets.keypoints, self.kp_sigma),
            "pose_prior": self.pose_prior(pose),
            "shape_prior": self.shape_prior(shape),
        }
        terms.update(self._unseen_priors(out.joints, pose, shape, targets))
        if use_shape_loss and targets.masks is not None:
            verts = self.body.render_vertices(out.vertices) if self.render.surface_offsets else out.vertices
            vpix, vdepth = project(verts, targets.K_crop)
            size = targets.masks.shape[-2:]
            soft = soft_part_masks(vpix, vdepth, self.body.faces, self.body.face_parts, tuple(size),
                                   config=self.render.soft)  # fmt: skip
            if targets.valid is not None:
                soft = soft * targets.valid
            present = targets.present if targets.masks.shape[1] == 6 else None
            l_shape = losses.shape_loss(soft, targets.masks, present)
            if targets.silhouette is not None and targets.fg is not None and bool(targets.silhouette.any()):
                l_sil = losses.shape_loss(soft, targets.fg, None)
                l_shape = torch.where(targets.silhouette, l_sil, l_shape)
            terms["shape"] = torch.where(targets.has_mask, l_shape, torch.zeros_like(l_shape))
        return terms

    def _unseen_priors(
        self, joints: torch.Tensor, pose: torch.Tensor, shape: torch.Tensor, targets: Targets
    ) -> dict[str, torch.Tensor]:
        """Priors for what a photo cut at the waist cannot show (``Targets.hips_unseen``/``legs_unseen``).

        upright: the torso axis (mid-hip to mid-shoulder, camera frame) tilted towards or away from
        the camera by more than ``UPRIGHT_TOLERANCE`` costs the squared excess angle (radians);
        people in photos mostly stand or sit upright and cameras are mostly level, and nothing
        else in the objective tells the lean when the hips are not seen. unseen_shape: the
        phenotypes held near the shape prior's mean, squared distance in units of 0.05: without
        legs a photo shows head and shoulders, mostly clothed, and nothing of stature or leg
        length, so the whole body shape stays close to the average adult (the demo portraits
        came out 2.0-2.2 m tall at BMI 30-37 with height and proportions alone held).
        unseen_pose (with ``LossWeights.unseen_pose`` > 0): the squared rotation (radians^2) of each
        limb joint that no labelled keypoint below it constrains (``limb_chains``: a thigh without
        knee and ankle, a shin without ankle, an upper arm without elbow and wrist, a forearm without
        wrist), so limbs cut by the frame rest in the A-pose instead of wandering.
        """
        out: dict[str, torch.Tensor] = {}
        if targets.hips_unseen is not None and bool(targets.hips_unseen.any()):
            up = (joints[:, 5] + joints[:, 6] - joints[:, 11] - joints[:, 12]) / 2
            pitch = torch.atan2(-up[:, 2], (-up[:, 1]).clamp_min(1e-6))
            excess = torch.relu(pitch.abs() - UPRIGHT_TOLERANCE)
            out["upright"] = torch.where(targets.hips_unseen, excess.square(), torch.zeros_like(excess))
        if self.weights.unseen_pose > 0 and self._limb_chains:
            seen = targets.keypoints[..., 2] > 0
            cost = torch.zeros_like(pose[:, 0, 0])
            for joint, below in self._limb_chains:
                unseen = ~seen[:, below].any(-1)
                cost = cost + torch.where(unseen, pose[:, joint].square().sum(-1), torch.zeros_like(cost))
            out["unseen_pose"] = cost
        if targets.legs_unseen is not None and bool(targets.legs_unseen.any()):
            mean = self.shape_prior.mean
            d = ((shape[:, : mean.shape[0]] - mean) / 0.05).square().sum(-1)
            out["unseen_shape"] = torch.where(targets.legs_unseen, d, torch.zeros_like(d))
        return out

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """Weighted sum of the terms present, (B,)."""
        w = self.weights
        return sum(getattr(w, k) * v for k, v in terms.items())
