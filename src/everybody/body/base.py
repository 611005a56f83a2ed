"""The one body-model interface every part of the project uses.

Conventions
-----------
* ``pose``: (B, J, 3) axis-angle in radians, J = ``len(model.joint_names)``,
  global orientation first. Each model documents its own frame.
* ``shape``: (B, S), S = ``len(model.shape_names)``.
* ``transl``: optional (B, 3) translation in metres, added to every output point.
* Outputs are in metres, float32 unless the model was moved to another dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class BodyOutput:
    """Result of a body-model forward pass.

    vertices: (B, N, 3) posed mesh, metres, on the topology the model was loaded with.
    joints: (B, 17, 3) COCO-17 keypoints of the posed mesh.
    rest_vertices: (B, N, 3) the same shape in the canonical (rest) pose, model frame.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    rest_vertices: torch.Tensor


class BodyModel(nn.Module):
    """Abstract body model. Subclasses set the attributes below and implement ``forward``.

    Attributes: ``joint_names`` (list[str], root first), ``shape_names`` (list[str]),
    ``faces`` (F, 3) long buffer, ``vertex_parts`` (N,) and ``face_parts`` (F,) long
    buffers with part ids 0..5 (see ``everybody.body.parts``), ``id`` (str,
    "<model>-<version>/<topology>").
    """

    joint_names: list[str]
    shape_names: list[str]
    id: str
    faces: torch.Tensor
    vertex_parts: torch.Tensor
    face_parts: torch.Tensor

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_shape(self) -> int:
        return len(self.shape_names)

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_parts.shape[0])

    def forward(
        self, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None = None, rotmat: torch.Tensor | None = None
    ) -> BodyOutput:
        """Posed mesh and joints. ``rotmat`` (B, J, 3, 3): the rotation matrices of ``pose`` when the
        caller has them (a regressor's output), used instead of converting ``pose`` again."""
        raise NotImplementedError

    def render_vertices(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) posed vertices as they should be rasterised for masks (default: as is)."""
        return vertices

    def full(self) -> BodyModel:
        """The same model on its full-resolution topology (itself when already full)."""
        return self

    def mean_shape(self, batch_size: int = 1) -> torch.Tensor:
        """(B, S) the model's mean / neutral shape parameters."""
        raise NotImplementedError

    def zero_pose(self, batch_size: int = 1) -> torch.Tensor:
        """(B, J, 3) the identity pose."""
        p = next(iter(self.buffers()))
        return torch.zeros(batch_size, self.num_joints, 3, dtype=p.dtype if p.is_floating_point() else torch.float32, device=p.device)

    def params_to_json(self, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None = None) -> dict:
        """Model-specific parameters of ONE body (unbatched tensors) as a JSON-ready dict."""
        d = {"pose": pose.detach().cpu().reshape(-1, 3).tolist(), "shape": dict(zip(self.shape_names, shape.detach().cpu().reshape(-1).tolist(), strict=True))}
        if transl is not None:
            d["transl"] = transl.detach().cpu().reshape(3).tolist()
        d["joint_names"] = list(self.joint_names)
        return d


def check_inputs(model: BodyModel, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None) -> int:
    """Validate forward inputs; returns the batch size. Raises ValueError with the offending field."""
    if pose.ndim != 3 or pose.shape[1:] != (model.num_joints, 3):
        raise ValueError(f"pose: expected (B, {model.num_joints}, 3) axis-angle, got {tuple(pose.shape)}")
    if shape.ndim != 2 or shape.shape[1] != model.num_shape:
        raise ValueError(f"shape: expected (B, {model.num_shape}), got {tuple(shape.shape)}")
    if shape.shape[0] != pose.shape[0]:
        raise ValueError(f"shape: batch {shape.shape[0]} != pose batch {pose.shape[0]}")
    if transl is not None and (transl.ndim != 2 or transl.shape != (pose.shape[0], 3)):
        raise ValueError(f"transl: expected ({pose.shape[0]}, 3), got {tuple(transl.shape)}")
    return pose.shape[0]
