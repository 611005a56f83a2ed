"""A quick FORMAT.md dataset of random bodies (smoke tests and benchmarks, not for training).

Unlike ``everybody.synth.generate`` (rendered images, exact part masks, annotation noise), this
writes only what a pipeline check needs, in about a second: keypoints projected from random
mild poses and shapes near the mean, a crude box mask around them and, optionally, the exact
gt (joints, vertices, rest vertices, parameters, K).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from everybody.camera import project
from everybody.data import DatasetWriter


def write_random_bodies(
    root: str | Path,
    body,
    n: int,
    size: int = 256,
    focal: float = 400.0,
    pose_std: float = 0.15,
    transl_std: float = 0.2,
    seed: int = 0,
    with_gt: bool = True,
    head_band: bool = False,
) -> Path:
    """Write ``n`` items ``im0000``... of ``size`` x ``size`` px to ``root``; returns ``root``.

    Bodies: ``body`` (a BodyModel) at ``pose_std`` rad of pose noise around its upright zero
    pose, shapes 0.1 around the mean, 4 m in front of a pinhole camera of focal ``focal`` px
    (principal point at the image centre), translation noise ``transl_std`` m. Keypoints have
    visibility 2. Mask: the keypoints' box labelled torso (2), its top band (one third of
    ``y0 + y1``) head (1) if ``head_band``.
    """
    g = torch.Generator().manual_seed(seed)
    pose = body.zero_pose(n) + pose_std * torch.randn(n, body.num_joints, 3, generator=g)
    pose[:, 0] = body.upright_orient
    shape = body.mean_shape(n)
    shape = shape + 0.1 * torch.randn(shape.shape, generator=g)
    transl = torch.tensor([0.0, 0.0, 4.0]) + transl_std * torch.randn(n, 3, generator=g)
    K = torch.tensor([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
    with torch.no_grad():
        out = body(pose, shape, transl)
    uv, _ = project(out.joints, K)
    with DatasetWriter(root) as w:
        for i in range(n):
            kp = torch.cat([uv[i], torch.full((uv.shape[1], 1), 2.0)], -1).numpy()
            x0, y0, x1, y1 = (int(v) for v in np.clip(np.concatenate([kp[:, :2].min(0), kp[:, :2].max(0)]), 0, size - 1))
            mask = np.zeros((size, size), np.uint8)
            mask[y0:y1, x0:x1] = 2
            if head_band:
                mask[y0 : (y0 + y1) // 3, x0:x1] = 1
            gt = None
            if with_gt:
                gt = dict(
                    joints3d=out.joints[i].numpy(),
                    vertices=out.vertices[i].numpy(),
                    rest_vertices=out.rest_vertices[i].numpy(),
                    body_model=body.id,
                    params=body.params_to_json(pose[i], shape[i], transl[i]),
                    K=K.numpy(),
                )
            w.add(f"im{i:04d}", kp, None, size, size, K=K.numpy(), mask=mask, gt=gt)
    return Path(root)
