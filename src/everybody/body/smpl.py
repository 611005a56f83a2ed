"""SMPL body model from a user's licensed model file (``.pkl`` or ``.npz``), pure PyTorch.

Frame and units: SMPL's own frame, metres, Y up, the body faces +Z, the subject's
left is +X. ``upright_orient`` (a rotation of pi about X) turns it into an upright
body facing an OpenCV camera (x right, y down, z forward).

Parameters: ``pose`` (B, 24, 3) axis-angle in radians, global orientation first,
joints in SMPL order (``SMPL_JOINT_NAMES``); ``shape`` (B, 10) betas. Reading and validating
the model file: ``everybody.body.smpl_file``.

Forward pass (linear blend skinning, Loper et al. 2015)::

    v_shaped = v_template + shapedirs . betas               (rest mesh, "T-pose")
    J        = J_regressor . v_shaped                         (24 rest joints)
    R_j      = Rodrigues(pose_j)                              (everybody.rotations, half-angle form)
    v_posed  = v_shaped + posedirs . vec(R_1..23 - I)         (pose blendshapes)
    G_j      = G_parent(j) . [R_j | J_j - J_parent(j)]        (kinematic chain)
    v        = sum_j w_vj (G_j . [v_posed - J_j])             (skinning)

COCO-17 keypoints (``BodyOutput.joints``), by default as in SPIN/VIBE:

* nose, eyes, ears: SMPL vertices 332 (nose), 2800 (left eye), 6260 (right eye),
  583 (left ear), 4071 (right ear) of the posed mesh (smplx ``vertex_ids['smplh']``);
  these need the official 6890-vertex topology.
* shoulders, elbows, wrists, hips, knees, ankles: the posed SMPL joints 16/17, 18/19,
  20/21, 1/2, 4/5, 7/8 (left/right). SMPL's hip joints lie inside the pelvis, higher and
  closer to the midline than annotated COCO hips; SPIN uses an extra regressor for
  better hips. Pass ``coco_regressor`` (a (17, 6890) vertex regressor in COCO order,
  ``.npy`` or ``.npz``) to use your own: joints are then ``coco_regressor @ vertices``.

``coco_regressor`` (property) is the effective (17, N) vertex regressor of the default
rule (exact in the rest pose: joint rows are J_regressor rows).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from everybody.body.base import BodyModel, BodyOutput, check_inputs
from everybody.body.keypoints import COCO17_NAMES
from everybody.body.parts import NUM_PARTS
from everybody.body.smpl_file import (
    NUM_BETAS,
    NUM_POSE_BASIS,
    NUM_SMPL_JOINTS,
    SMPL_GENDERS,
    SMPLFileError,
    read_coco_regressor,
    read_smpl_file,
    resolve_model_path,
)
from everybody.rotations import axis_angle_to_rotmat

__all__ = [
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "COCO_FACE_VERTEX_IDS",
    "COCO_BODY_SMPL_JOINTS",
    "SMPL_JOINT_TO_PART",
    "SMPLBody",
    "load_smpl",
]

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
SMPL_PARENTS: tuple[int, ...] = (
    -1,
    0,
    0,
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
    9,
    9,
    12,
    13,
    14,
    16,
    17,
    18,
    19,
    20,
    21,
)
SMPL_NUM_VERTICES = 6890
DENSITY_KG_M3 = 985.0

# SMPL vertex ids of the face keypoints (smplx vertex_ids['smplh'], used by SPIN/VIBE).
COCO_FACE_VERTEX_IDS: dict[str, int] = {
    "nose": 332,
    "left_eye": 2800,
    "right_eye": 6260,
    "left_ear": 583,
    "right_ear": 4071,
}
# COCO body keypoints taken from SMPL joints (SMPL's left joints are odd: 1 left_hip, 16 left_shoulder...).
COCO_BODY_SMPL_JOINTS: dict[str, int] = {
    "left_shoulder": 16, "right_shoulder": 17, "left_elbow": 18, "right_elbow": 19,
    "left_wrist": 20, "right_wrist": 21, "left_hip": 1, "right_hip": 2,
    "left_knee": 4, "right_knee": 5, "left_ankle": 7, "right_ankle": 8,
}  # fmt: skip
# Part id (everybody.body.parts) of each SMPL joint's skinning region: neck/head -> head, collars and
# spine -> torso, shoulder..hand -> arm of its side, hip..foot -> leg of its side.
SMPL_JOINT_TO_PART: tuple[int, ...] = (1, 4, 5, 1, 4, 5, 1, 4, 5, 1, 4, 5, 0, 1, 1, 0, 2, 3, 2, 3, 2, 3, 2, 3)


def _chain_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joints grouped by depth in the kinematic tree (root level first)."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return [np.nonzero(depth == d)[0] for d in range(int(depth.max()) + 1)]


class SMPLBody(BodyModel):
    """SMPL (10 betas, 24 joints) with batched LBS written in plain torch. Build with ``load_smpl``.

    Buffers: v_template (N, 3), shapedirs (10, 3N), posedirs (207, 3N), J_regressor (24, N),
    weights (N, 24), faces (F, 3) long, vertex_parts (N,), face_parts (F,) long, and the COCO
    buffers coco_vertex_regressor (17, N) and coco_joint_select (17, 24).
    """

    def __init__(
        self,
        data: dict[str, np.ndarray],
        gender: str = "neutral",
        coco_regressor: np.ndarray | None = None,
        waist_loop: Sequence[int] | None = None,
        dtype: torch.dtype = torch.float32,
        source: str = "",
    ) -> None:
        super().__init__()
        n = data["v_template"].shape[0]
        self.gender = gender
        self.id = f"smpl/{gender}"
        self.source = source
        self.joint_names = list(SMPL_JOINT_NAMES)
        self.shape_names = [f"beta{i}" for i in range(NUM_BETAS)]
        self.coco_names = list(COCO17_NAMES)

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

        self.register_buffer("v_template", t(data["v_template"]))
        self.register_buffer("shapedirs", t(data["shapedirs"].reshape(3 * n, NUM_BETAS).T))
        self.register_buffer("posedirs", t(data["posedirs"].reshape(3 * n, NUM_POSE_BASIS).T))
        self.register_buffer("J_regressor", t(data["J_regressor"]))
        self.register_buffer("weights", t(data["weights"]))
        faces = torch.as_tensor(data["f"], dtype=torch.long)
        self.register_buffer("faces", faces)

        parents = np.asarray(data["parents"], dtype=np.int64)
        self.parents = parents.tolist()
        levels = _chain_levels(parents)
        order = np.concatenate(levels)
        position = np.empty_like(order)
        position[order] = np.arange(len(order))
        # Per non-root level: (joint ids, positions of their parents in the processing order).
        self._levels = [(torch.as_tensor(lv), torch.as_tensor(position[parents[lv]])) for lv in levels[1:]]
        self._root = torch.as_tensor(levels[0])
        self._inverse_order = torch.as_tensor(position)
        self._parent_index = torch.as_tensor(np.maximum(parents, 0))

        # Parts: skinning weight summed per part, argmax; faces by majority of their vertices.
        joint_part = torch.as_tensor(SMPL_JOINT_TO_PART)
        part_weight = torch.zeros(n, NUM_PARTS, dtype=torch.float64)
        part_weight.index_add_(1, joint_part, torch.as_tensor(data["weights"], dtype=torch.float64))
        vertex_parts = part_weight.argmax(1)
        votes = F.one_hot(vertex_parts[faces], NUM_PARTS).sum(1)  # (F, 6)
        self.register_buffer("vertex_parts", vertex_parts)
        self.register_buffer("face_parts", votes.argmax(1))

        # COCO-17: joints = coco_vertex_regressor @ vertices + coco_joint_select @ posed SMPL joints.
        sel = torch.zeros(len(COCO17_NAMES), NUM_SMPL_JOINTS, dtype=dtype)
        vreg = torch.zeros(len(COCO17_NAMES), n, dtype=dtype)
        if coco_regressor is not None:
            vreg = t(coco_regressor)
            self.coco_source = "user vertex regressor"
        else:
            if n != SMPL_NUM_VERTICES:
                raise SMPLFileError(
                    f"{source}: model has {n} vertices; the default COCO face vertex ids need the "
                    "6890-vertex SMPL topology: pass coco_regressor (17, N)"
                )
            for i, name in enumerate(COCO17_NAMES):
                if name in COCO_FACE_VERTEX_IDS:
                    vreg[i, COCO_FACE_VERTEX_IDS[name]] = 1.0
                else:
                    sel[i, COCO_BODY_SMPL_JOINTS[name]] = 1.0
            self.coco_source = "SPIN/VIBE: smplh face vertex ids + SMPL joints"
        self.register_buffer("coco_vertex_regressor", vreg)
        self.register_buffer("coco_joint_select", sel)

        self.waist_loop = None if waist_loop is None else [int(i) for i in waist_loop]
        if self.waist_loop is not None and (
            len(self.waist_loop) < 3 or not all(0 <= i < n for i in self.waist_loop)
        ):
            raise ValueError(f"waist_loop: expected >= 3 vertex ids in [0, {n})")
        # SMPL (Y up, facing +Z) -> upright, facing an OpenCV camera: rotation of pi about X.
        self.register_buffer("upright_orient", torch.tensor([np.pi, 0.0, 0.0], dtype=dtype), persistent=False)

    # ------------------------------------------------------------------ core maths

    def shaped(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, 10) betas -> (B, N, 3) rest (zero-pose) mesh, model frame."""
        n = self.v_template.shape[0]
        return self.v_template + (shape @ self.shapedirs).view(-1, n, 3)

    def _kinematic_chain(self, rot: torch.Tensor, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Global (B, 24, 3, 3) rotations and (B, 24, 3) positions of the posed joints."""
        offset = (joints - joints[:, self._parent_index]).unsqueeze(-1)  # bone vectors (root's unused)
        g_rot = rot[:, self._root]
        g_pos = joints[:, self._root]
        for ids, ppos in self._levels:  # one step per tree depth (9 for SMPL), batched over joints
            p_rot = g_rot[:, ppos]
            g_rot = torch.cat([g_rot, p_rot @ rot[:, ids]], dim=1)
            g_pos = torch.cat([g_pos, g_pos[:, ppos] + (p_rot @ offset[:, ids]).squeeze(-1)], dim=1)
        return g_rot[:, self._inverse_order], g_pos[:, self._inverse_order]

    def forward(
        self, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None = None, rotmat: torch.Tensor | None = None
    ) -> BodyOutput:
        """pose (B, 24, 3) axis-angle, shape (B, 10), transl (B, 3) metres -> BodyOutput (model frame)."""
        b = check_inputs(self, pose, shape, transl)
        n = self.v_template.shape[0]
        v_shaped = self.shaped(shape)
        j_rest = self.J_regressor @ v_shaped  # (B, 24, 3)
        rot = rotmat if rotmat is not None else axis_angle_to_rotmat(pose, form="half_angle")  # (B, 24, 3, 3)
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        pose_feature = (rot[:, 1:] - eye).reshape(b, NUM_POSE_BASIS)
        v_posed = v_shaped + (pose_feature @ self.posedirs).view(b, n, 3)

        g_rot, g_pos = self._kinematic_chain(rot, j_rest)
        g_trans = g_pos - (g_rot @ j_rest.unsqueeze(-1)).squeeze(-1)  # maps rest points to posed points
        t_rot = (self.weights @ g_rot.reshape(b, NUM_SMPL_JOINTS, 9)).view(b, n, 3, 3)
        t_trans = self.weights @ g_trans
        verts = (t_rot @ v_posed.unsqueeze(-1)).squeeze(-1) + t_trans

        coco = self.coco_vertex_regressor @ verts + self.coco_joint_select @ g_pos
        if transl is not None:
            verts = verts + transl[:, None]
            coco = coco + transl[:, None]
        return BodyOutput(vertices=verts, joints=coco, rest_vertices=v_shaped)

    # ------------------------------------------------------------------ helpers

    @property
    def coco_regressor(self) -> torch.Tensor:
        """(17, N) effective COCO vertex regressor (exact in the rest pose; joint rows from J_regressor)."""
        return self.coco_vertex_regressor + self.coco_joint_select @ self.J_regressor

    def mean_shape(self, batch_size: int = 1) -> torch.Tensor:
        """(B, 10) zeros: SMPL's mean shape."""
        return torch.zeros(batch_size, NUM_BETAS, dtype=self.v_template.dtype, device=self.v_template.device)

    def anthropometry(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rest-pose measurements of (B, 10) betas, each (B,): height_m (extent along Y, the up axis),
        mass_kg (mesh volume x 985 kg/m^3; the mesh must be closed), bmi (kg/m^2), waist_m
        (perimeter of ``waist_loop`` in the rest pose; only when the model has one: FORMAT.md's
        anthropometry is optional per key, and a fit file holds finite values only)."""
        v = self.shaped(shape)
        height = v[..., 1].amax(-1) - v[..., 1].amin(-1)
        tri = v[:, self.faces]  # (B, F, 3, 3)
        volume = (tri[:, :, 0] * torch.linalg.cross(tri[:, :, 1], tri[:, :, 2], dim=-1)).sum(
            (-1, -2)
        ).abs() / 6.0
        mass = DENSITY_KG_M3 * volume
        out = {"height_m": height, "mass_kg": mass, "bmi": mass / height**2}
        if self.waist_loop is not None:
            loop = v[:, self.waist_loop]
            out["waist_m"] = (loop - loop.roll(1, dims=1)).norm(dim=-1).sum(-1)
        return out


def load_smpl(
    model_path: str | Path,
    gender: str = "neutral",
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    coco_regressor: str | Path | np.ndarray | None = None,
    waist_loop: Sequence[int] | None = None,
) -> SMPLBody:
    """Load SMPL from an official ``.pkl`` (chumpy not required) or an ``.npz`` with the same keys.

    model_path: the file, or a folder holding ``SMPL_<GENDER>.pkl``/``.npz`` (also under ``smpl/``).
    gender: "neutral", "male" or "female" (names the id ``smpl/<gender>`` and the file in a folder).
    coco_regressor: optional (17, N) COCO-order vertex regressor (``.npy``/``.npz`` path or array);
    required when the mesh is not SMPL's 6890-vertex topology.
    waist_loop: optional closed loop of vertex ids for ``anthropometry()['waist_m']``.
    """
    if gender not in SMPL_GENDERS:
        raise ValueError(f"gender: expected one of {SMPL_GENDERS}, got {gender!r}")
    path = resolve_model_path(model_path, gender)
    data = read_smpl_file(path)
    n = data["v_template"].shape[0]
    reg: np.ndarray | None
    if coco_regressor is None:
        reg = None
    elif isinstance(coco_regressor, np.ndarray):
        reg = np.asarray(coco_regressor, dtype=np.float64)
        if reg.shape != (len(COCO17_NAMES), n):
            raise SMPLFileError(f"coco_regressor: shape {reg.shape}, expected (17, {n})")
    else:
        reg = read_coco_regressor(coco_regressor, n)
    model = SMPLBody(
        data, gender=gender, coco_regressor=reg, waist_loop=waist_loop, dtype=dtype, source=str(path)
    )
    return model.to(device)
