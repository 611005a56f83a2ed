"""Geometry of the pose samplers (``poses``, ``poses_wide``): anatomical angles to bone
directions and rotations, Anny's vertex-to-bone sets, the uniform cursor and view rotations.

Anny frame: Z up, the body faces -Y, the subject's left is +X (see ``poses``). Angles are in
degrees where a name says so (``flex``, ``abd``, ``elev``, ``plane``), rotation vectors in
radians. Directions are "left-canonical": right-side limbs mirror them (``mirror``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import roma
import torch
from torch import Tensor

__all__ = [
    "DEG",
    "Draw",
    "Cursor",
    "dir_flex_abd",
    "dir_elev_plane",
    "elev_plane_of",
    "swing",
    "compose",
    "mirror",
    "dominant_bones",
    "dominant_bone_names",
    "side_vertices",
    "merge_families",
    "view_rotation",
    "apply_view",
]

DEG = math.pi / 180.0

# draw(idx, shape): uniforms (len(idx), *shape) from the random streams of items idx
Draw = Callable[[Tensor, tuple[int, ...]], Tensor]


class Cursor:
    """Hands out columns of a (B, U) uniform block in a fixed order (the pose samplers' layout)."""

    def __init__(self, u: Tensor) -> None:
        self.u = u
        self.i = 0

    def take(self) -> Tensor:
        if self.i >= self.u.shape[1]:
            raise RuntimeError("pose sampler: too few uniforms per pose (num_uniforms) for the layout")
        col = self.u[:, self.i]
        self.i += 1
        return col

    def U(self, lo: float, hi: float) -> Tensor:
        return lo + (hi - lo) * self.take()


def dir_flex_abd(flex: Tensor, abd: Tensor) -> Tensor:
    """Left-canonical limb direction from flexion (forward, -Y) and abduction (outward, +X), degrees."""
    f, a = flex * DEG, abd * DEG
    return torch.stack([torch.sin(a), -torch.sin(f) * torch.cos(a), -torch.cos(f) * torch.cos(a)], -1)


def dir_elev_plane(elev: Tensor, plane: Tensor) -> Tensor:
    """Left-canonical arm direction: elevation from hanging down, plane 0 = sideways, 90 = forward."""
    e, p = elev * DEG, plane * DEG
    return torch.stack([torch.sin(e) * torch.cos(p), -torch.sin(e) * torch.sin(p), -torch.cos(e)], -1)


def elev_plane_of(d: Tensor) -> tuple[Tensor, Tensor]:
    elev = torch.rad2deg(torch.acos((-d[:, 2]).clamp(-1, 1)))
    plane = torch.rad2deg(torch.atan2(-d[:, 1], d[:, 0]))
    return elev, plane


def swing(a: Tensor, b: Tensor) -> Tensor:
    """(B, 3) rotation vectors of the minimal rotations taking unit a to unit b."""
    c = torch.linalg.cross(a.expand_as(b), b, dim=-1)
    s = c.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    ang = torch.atan2(s, cos)
    return c / s.clamp_min(1e-9) * ang


def compose(*rotvecs: Tensor) -> Tensor:
    """Rotation vector of R_1 R_2 ... R_k (applied right to left)."""
    R = roma.rotvec_to_rotmat(rotvecs[0])
    for r in rotvecs[1:]:
        R = R @ roma.rotvec_to_rotmat(r)
    return roma.rotmat_to_rotvec(R)


def mirror(rv: Tensor) -> Tensor:
    """Mirror a rotation vector through the sagittal (x = 0) plane."""
    return rv * rv.new_tensor([1.0, -1.0, -1.0])


def dominant_bones(raw: torch.nn.Module) -> Tensor:
    """(N,) long: the bone of each vertex's largest skinning weight (an ``anny.Anny`` module)."""
    w = raw.vertex_bone_weights.detach()
    idx = raw.vertex_bone_indices.detach().long()
    return idx.gather(1, w.argmax(1, keepdim=True))[:, 0]


def dominant_bone_names(raw: torch.nn.Module) -> list[str]:
    """The name of each vertex's dominant bone (``dominant_bones``)."""
    labels = list(raw.bone_labels)
    return [labels[i] for i in dominant_bones(raw).tolist()]


def side_vertices(names: list[str], side: str, keys: tuple[str, ...], stride: int) -> Tensor:
    """Every ``stride``-th vertex whose dominant bone is on ``side`` ("L"/"R") and names one of ``keys``."""
    sel = [i for i, nm in enumerate(names) if nm.endswith("." + side) and any(k in nm for k in keys)]
    return torch.tensor(sel[::stride], dtype=torch.long)


def merge_families(base: dict[str, Tensor], families: list[dict[str, Tensor]], fam: Tensor) -> dict[str, Tensor]:
    """Per-item angles: each item takes, for every key, the value of its own family's dict
    (``families[fam[b]]``) where that family sets the key, else the shared ``base`` value."""
    params = {}
    for key, val in base.items():
        for k, fp in enumerate(families):
            if key in fp:
                sel = (fam == k).view(-1, *([1] * (val.ndim - 1)))
                val = torch.where(sel, fp[key], val)
        params[key] = val
    return params


def view_rotation(yaw: Tensor, pitch: Tensor, roll: Tensor) -> Tensor:
    """(B,) radians -> (B, 3, 3) camera-frame rotation R = R_z(roll) R_x(pitch) R_y(yaw).

    OpenCV camera axes: yaw turns the upright body about the vertical (y, down) axis, pitch tilts it
    about x (towards / away from the camera), roll about the optical axis z.
    """
    z = torch.zeros_like(yaw)
    ry = roma.rotvec_to_rotmat(torch.stack([z, yaw, z], -1))
    rx = roma.rotvec_to_rotmat(torch.stack([pitch, z, z], -1))
    rz = roma.rotvec_to_rotmat(torch.stack([z, z, roll], -1))
    return rz @ rx @ ry


def apply_view(pose: Tensor, R: Tensor) -> Tensor:
    """Compose a camera-frame rotation (B, 3, 3) onto the root: R_root <- R R_root."""
    out = pose.clone()
    out[:, 0] = roma.rotmat_to_rotvec(R @ roma.rotvec_to_rotmat(pose[:, 0]))
    return out
