"""One chunk of synthetic items: bodies, poses, camera, rendering, visibility, noise, appearance.

``World.chunk(split, seed, start)`` computes items [start, start + batch_size) of a split, always
the whole chunk (so floating-point batching is identical between runs). Every random number
comes from the items' own streams (``streams``), drawn in a fixed order: view, shape rounds,
pose rounds, camera (then the occluders in the wide world), mask noise, keypoint jitter and
drops, appearance and pixel noise. The noise streams are drawn whether or not ``clean`` is set,
so a clean and a noisy run with the same seed hold the same bodies, cameras and images.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from everybody import body
from everybody.camera import project
from everybody.render import rasterize
from everybody.render.front import front_faces, rasterize_front
from everybody.synth.config import SHAPE_CANDIDATES, SynthConfig
from everybody.synth.noise import bbox_from_mask, keypoint_noise, mask_noise
from everybody.synth.occluders import NUM_OCCLUDER_UNIFORMS, sample_occluders
from everybody.synth.placement import (
    NUM_CAMERA_UNIFORMS,
    NUM_WIDE_CAMERA_UNIFORMS,
    framing_sets,
    intrinsics,
    standard_camera,
    wide_camera,
)
from everybody.synth.poses import NUM_VIEW_UNIFORMS, PoseSampler, sample_poses, sample_view
from everybody.synth.poses_wide import WidePoseSampler
from everybody.synth.shading import NUM_APPEARANCE_UNIFORMS, sample_appearance, shade
from everybody.synth.shapes import ShapeSampler, sample_shapes
from everybody.synth.streams import Streams, item_seed
from everybody.synth.visibility import keypoint_visibility

__all__ = ["World"]


class World:
    """Anny, the samplers and the constants shared by the chunks of one run."""

    def __init__(self, config: SynthConfig) -> None:
        self.config = config
        self.model = body.load("anny")
        self.shapes = ShapeSampler(self.model, config.shape_config())
        self.wide = config.poses == "wide"
        sampler = WidePoseSampler if self.wide else PoseSampler
        self.poses = sampler(self.model, config.pose_config())
        self.shading = config.shading_config()
        self.faces = self.model.faces
        self.face_parts = self.model.face_parts
        self.lut = torch.cat([torch.zeros(1, dtype=torch.long), self.face_parts.long() + 1])
        if self.wide:
            self.framed, self.anchor = framing_sets(self.model)
            self.occluders = config.wide.occluder_config()

    def chunk(self, split: str, seed: int, start: int) -> dict[str, Any]:
        """Items [start, start + batch_size) of a split: a dict of batched tensors (pose, shape,
        transl, K, vertices, joints, labels, mask, image, keypoints, bbox, ...; see ``generate``)."""
        cfg = self.config
        S = cfg.image_size
        B = cfg.batch_size
        rng = Streams([item_seed(seed, split, start + i) for i in range(B)])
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
            uc = rng.uniform(allb, (NUM_WIDE_CAMERA_UNIFORMS,))
            f, transl, framing = wide_camera(uc, cfg.wide, S, out0.vertices, self.framed, self.anchor)
            u_occ = rng.uniform(allb, (NUM_OCCLUDER_UNIFORMS,))
        else:
            uc = rng.uniform(allb, (NUM_CAMERA_UNIFORMS,))
            f, transl = standard_camera(uc, cfg, out0.vertices)
        K = intrinsics(f, S)
        # the posed mesh moved by transl: exactly what ``m(pose, shape, transl)`` computes (vertices
        # + transl, then the model's COCO regressor), without a second skinning pass
        verts = out0.vertices + transl[:, None, :]
        reg = getattr(m, "coco_regressor", None)
        if reg is not None:
            joints = torch.einsum("kn,bnc->bkc", reg, verts)
        else:  # pragma: no cover - other adapters
            with torch.no_grad():
                joints = m(pose, shape, transl).joints
        vpix, vdepth = project(verts, K)
        front = front_faces(vpix, vdepth, self.faces)
        if cfg.rasterizer == "fast":
            face_index, bary, _ = rasterize_front(vpix, vdepth, self.faces, (S, S), front=front)
        else:
            face_index, bary, _ = rasterize(vpix, vdepth, self.faces, (S, S))
        labels = self.lut[face_index + 1].to(torch.uint8)
        jpix, _ = project(joints, K)
        vis = keypoint_visibility(
            joints, jpix, verts, vpix, self.faces, self.face_parts, K, (S, S),
            cfg.occlusion_radius_factor, cfg.occlusion_min_m, front,
        )  # fmt: skip
        occ_mask = occ_rgb = None
        occ_count = torch.zeros(B, dtype=torch.long)
        if self.wide:
            labels, vis, occ_mask, occ_rgb, occ_count = self._occlude(u_occ, labels, vis, jpix)
        clean_kp = torch.cat([jpix, vis[..., None].to(jpix.dtype)], -1)
        # annotation noise (drawn even when clean, so clean and noisy runs share bodies and images)
        blk = cfg.mask_noise_block
        u_mask = rng.uniform(allb, (2, math.ceil(S / blk), math.ceil(S / blk)))
        u_jit = rng.normal(allb, (17, 2))
        u_drop = rng.uniform(allb, (17,))
        if cfg.clean:
            mask, kp = labels, clean_kp.clone()
        else:
            mask = mask_noise(labels, u_mask, cfg.mask_noise, cfg.mask_noise_prob)
            kp = keypoint_noise(
                jpix, vis, bbox_from_mask(labels), u_jit, u_drop, cfg.kp_jitter, cfg.kp_drop, S
            )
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
                image = self._paint_occluders(image, occ_mask, occ_rgb, noise)
        box = bbox_from_mask(mask)
        return {
            "pose": pose, "shape": shape, "transl": transl, "K": K, "family": family, "rounds": rounds,
            "view": view_ang, "anthro": anthro, "vertices": verts, "joints": joints,
            "rest_vertices": out0.rest_vertices, "labels": labels, "mask": mask, "image": image,
            "keypoints": kp, "keypoints_clean": clean_kp, "bbox": box, "framing": framing,
            "occluder_mask": occ_mask, "occluders": occ_count,
        }  # fmt: skip

    def _occlude(
        self, u: Tensor, labels: Tensor, vis: Tensor, jpix: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Wide world: occluders from uniforms u; covered pixels leave the label maps (B, H, W),
        covered visible keypoints become v = 1. Returns (labels, vis, occluder mask (B, H, W)
        bool, occluder colours (B, H, W, 3), count (B,))."""
        B, S = labels.shape[0], labels.shape[-1]
        occ_mask, occ_rgb, occ_count = sample_occluders(
            u, labels > 0, bbox_from_mask(labels), S, self.occluders
        )
        labels = torch.where(occ_mask, torch.zeros_like(labels), labels)
        q = torch.floor(jpix).long()
        inimg = vis > 0
        qi, qj = q[..., 1].clamp(0, S - 1), q[..., 0].clamp(0, S - 1)
        hidden = occ_mask[torch.arange(B)[:, None], qi, qj] & inimg
        vis = torch.where(hidden & (vis == 2), torch.ones_like(vis), vis)
        return labels, vis, occ_mask, occ_rgb, occ_count

    def _paint_occluders(
        self, image: Tensor, occ_mask: Tensor, occ_rgb: Tensor, noise: Tensor | None
    ) -> Tensor:
        """Paste the occluders' colours (with the image's pixel noise) over the uint8 image (B, H, W, 3)."""
        rgb = occ_rgb
        if noise is not None:
            rgb = rgb + (noise.to(rgb.dtype) - 0.5) * (2 * 3**0.5 * self.shading.pixel_noise)
        rgb = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8)
        return torch.where(occ_mask[..., None], rgb, image)
