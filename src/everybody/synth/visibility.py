"""Clean COCO-17 keypoint visibility of synthetic bodies, by ray casting the posed mesh.

A keypoint projected outside the image (or behind the camera) gets v = 0. Otherwise the ray
through the centre of its pixel is cast against the front-facing faces of the (watertight)
mesh, i.e. the surfaces where the ray enters the body (``render.front.ray_hits``). It is
occluded (v = 1) if (a) the ray enters a body part other than the keypoint's own parts
(``KEYPOINT_PARTS``: head for the face points, torso + arm for a shoulder, torso + leg for a
hip, the limb for the others) more than 5 mm in front of it, or (b) the first surface hit is
farther than max(``occlusion_min_m``, ``occlusion_radius_factor`` x r) from the keypoint, r
being the distance from the keypoint to the nearest mesh vertex (the local body radius): the
point is hidden deep behind its own part, e.g. the far ear seen through the head or a wrist
behind its own hand. Otherwise v = 2. Layered geometry inside one part (eyelids and eyeballs,
skin folds) never occludes its own keypoints.
"""

from __future__ import annotations

import torch
from torch import Tensor

from everybody.body.parts import NUM_PARTS
from everybody.render.front import FrontFaces, front_faces, ray_hits

__all__ = ["KEYPOINT_PARTS", "keypoint_visibility"]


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
    front: FrontFaces | None = None,
) -> Tensor:
    """Clean COCO visibility (B, 17) long in {0, 1, 2} (rule in the module docstring).

    joints (B, 17, 3) camera frame, pix (B, 17, 2) their projections, vertices (B, N, 3) camera
    frame, vpix (B, N, 2) vertex projections, faces (F, 3), face_parts (F,) part ids 0..5,
    K (B, 3, 3), size (H, W); ``front``: ``render.front.front_faces(vpix, depths, faces)`` to reuse.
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
    if front is None:
        front = front_faces(vpix, vertices[..., 2], faces)
    ray, z, f = ray_hits(front, q)
    z = z.to(joints.dtype)
    nrays = B * J
    own = torch.zeros(J, NUM_PARTS, dtype=torch.bool)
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
