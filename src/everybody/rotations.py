"""Batched rotation conversions: 6D <-> rotation matrix <-> axis-angle (torch, differentiable).

Conventions
-----------
* Rotation matrices act on column vectors: ``x' = R @ x``; shape (..., 3, 3).
* Axis-angle (rotation vector): (..., 3), direction = axis, norm = angle in radians, in [0, pi].
* 6D (Zhou et al., CVPR 2019), two layouts of the first two columns of R, each (..., 6):

  - ``layout="columns"`` (the Anny regressor's ``pose6d``): first column, then second column,
    ``(R00, R10, R20, R01, R11, R21)``;
  - ``layout="spin"`` (SPIN's ``rot6d_to_rotmat``, VPoser's ``ContinousRotReprDecoder``): the
    row-major (3, 2) matrix of those columns, ``(R00, R01, R10, R11, R20, R21)``.

  ``rot6d_to_rotmat`` orthonormalises an arbitrary 6-vector with Gram-Schmidt.

Who computes what
-----------------
``roma`` is the library for every conversion it computes bit for bit like the code it replaced:
``roma.rotvec_to_rotmat`` / ``roma.rotmat_to_rotvec`` (Anny, pose sampling, recovery, SPIN,
VPoser, call them directly) and ``roma.special_gramschmidt`` (the "spin" layout). Hand code is kept
where roma's arithmetic differs in the last bits, so that results stay bit-identical:

* ``axis_angle_to_rotmat``: Rodrigues in two forms, ``"one_minus_cos"`` (the regressor's training
  targets and initial mean pose) and ``"half_angle"`` (the SMPL body model); roma's own Rodrigues
  agrees with neither bit for bit.
* ``rotmat_to_axis_angle`` (branch-free Shepperd quaternions, the regressor's output pose) and
  the "columns" 6D layout (roma reads the columns strided and rounds the norms differently).

Every hand function is branch-free on values (``torch.where`` instead of Python ``if``, no
in-place writes, no ``.item()``), so it works under ``torch.func.vmap`` and ``torch.func.grad``;
gradients are finite at the identity and at angle pi.
"""

from __future__ import annotations

from typing import Literal

import roma
import torch
from torch import Tensor

__all__ = [
    "Rot6dLayout",
    "RodriguesForm",
    "rot6d_to_rotmat",
    "rotmat_to_rot6d",
    "axis_angle_to_rotmat",
    "rotmat_to_axis_angle",
    "rot6d_to_axis_angle",
    "axis_angle_to_rot6d",
    "rotmat_to_quaternion",
    "quaternion_to_axis_angle",
]

Rot6dLayout = Literal["columns", "spin"]
RodriguesForm = Literal["one_minus_cos", "half_angle"]

_EPS = 1e-8
_SPIN_EPS = 1e-12  # torch.nn.functional.normalize's eps, SPIN's normalisation


def _check_last(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[x.ndim - len(shape) :]) != shape or x.ndim < len(shape):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")


def _check_layout(layout: str) -> None:
    if layout not in ("columns", "spin"):
        raise ValueError(f"layout: expected 'columns' or 'spin', got {layout!r}")


def rot6d_to_rotmat(x: Tensor, layout: Rot6dLayout = "columns") -> Tensor:
    """(..., 6) -> (..., 3, 3) via Gram-Schmidt on the two columns a1, a2 (layouts in the module
    docstring): b1 = a1 / |a1|, b2 = the unit part of a2 orthogonal to b1, b3 = b1 x b2."""
    _check_last(x, (6,), "rot6d")
    _check_layout(layout)
    if layout == "spin":
        return roma.special_gramschmidt(x.reshape(*x.shape[:-1], 3, 2), epsilon=_SPIN_EPS)
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / a2p.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotmat_to_rot6d(R: Tensor, layout: Rot6dLayout = "columns") -> Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns in ``layout``."""
    _check_last(R, (3, 3), "rotmat")
    _check_layout(layout)
    if layout == "spin":
        return R[..., :, :2].reshape(*R.shape[:-2], 6)
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def axis_angle_to_rotmat(r: Tensor, form: RodriguesForm = "one_minus_cos") -> Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) by Rodrigues' formula.

    R = I + a K + b K^2 with K = [r]_x, t = |r|, a = sin(t)/t and b = (1 - cos t)/t^2, written as
    ``(1 - cos t) / t^2`` (``form="one_minus_cos"``, Taylor series below t = 1e-4: the regressor)
    or ``2 sin^2(t/2) / t^2`` (``form="half_angle"``, Taylor series below t = 1e-3: the SMPL
    body model). The series keep the value and its gradient finite at the identity.
    """
    _check_last(r, (3,), "axis_angle")
    if form not in ("one_minus_cos", "half_angle"):
        raise ValueError(f"form: expected 'one_minus_cos' or 'half_angle', got {form!r}")
    theta2 = (r * r).sum(-1)[..., None, None]  # (..., 1, 1)
    small = theta2 < (1e-6 if form == "half_angle" else 1e-8)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    if form == "half_angle":
        b = torch.where(small, 0.5 - theta2 / 24, 2.0 * torch.sin(0.5 * theta) ** 2 / theta2_safe)
    else:
        b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = r.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*r.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + a * K + b * (K @ K)


def rotmat_to_quaternion(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Branch-free Shepperd method: the four candidate formulas are all evaluated and the numerically
    best one (largest denominator) is selected per item.
    """
    _check_last(R, (3, 3), "rotmat")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * q_k^2 for k = w, x, y, z
    t = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    # candidate k: 4 q_k * q (unnormalised), rows are (w, x, y, z)
    cands = torch.stack(
        [
            torch.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
            torch.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], -1),
            torch.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], -1),
        ],
        dim=-2,
    )  # (..., 4, 4)
    best = t.argmax(-1)  # (...)
    onehot = torch.nn.functional.one_hot(best, 4).to(R.dtype)  # (..., 4)
    q = (cands * onehot[..., None]).sum(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_axis_angle(q: Tensor) -> Tensor:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3) rotation vectors with angle in [0, pi]."""
    _check_last(q, (4,), "quaternion")
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < 1e-12
    n = torch.where(small, torch.ones_like(n2), n2).sqrt()
    # angle / |v| = 2 atan2(|v|, w) / |v|; for |v| -> 0: 2 / w (w -> 1) with a cubic correction
    w_s = torch.where(small, w, torch.ones_like(w))  # |w| ~ 1 where small; 1 elsewhere keeps both branches finite
    factor = torch.where(small, 2 / w_s - 2 * n2 / (3 * w_s**3), 2 * torch.atan2(n, w) / n)
    return v * factor


def rotmat_to_axis_angle(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3) rotation vectors (via quaternions; exact at 0 and pi)."""
    return quaternion_to_axis_angle(rotmat_to_quaternion(R))


def rot6d_to_axis_angle(x: Tensor, layout: Rot6dLayout = "columns") -> Tensor:
    """(..., 6) -> (..., 3)."""
    return rotmat_to_axis_angle(rot6d_to_rotmat(x, layout))


def axis_angle_to_rot6d(r: Tensor, layout: Rot6dLayout = "columns") -> Tensor:
    """(..., 3) -> (..., 6) (Rodrigues in its default form)."""
    return rotmat_to_rot6d(axis_angle_to_rotmat(r), layout)
