"""Tests of everybody.rotations: the two 6D layouts, the two Rodrigues forms, roma agreement, vmap."""

from __future__ import annotations

import pytest
import roma
import torch
from torch.func import vmap

from everybody import rotations as rot

DT = torch.float64


def _rotvecs(n: int, seed: int = 0) -> torch.Tensor:
    r = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=DT)
    r[0] = 0.0
    r[1] = 1e-6
    return r


def test_layouts_name_the_same_columns() -> None:
    """"columns" is (col0, col1); "spin" is the row-major (3, 2) of the same two columns."""
    R = rot.axis_angle_to_rotmat(_rotvecs(32))
    cols, spin = rot.rotmat_to_rot6d(R), rot.rotmat_to_rot6d(R, layout="spin")
    torch.testing.assert_close(cols, torch.cat([R[..., 0], R[..., 1]], -1))
    torch.testing.assert_close(spin, R[..., :2].reshape(-1, 6))
    torch.testing.assert_close(spin.reshape(-1, 3, 2).transpose(-1, -2).reshape(-1, 6), cols)
    for layout in ("columns", "spin"):
        torch.testing.assert_close(rot.rot6d_to_rotmat(rot.rotmat_to_rot6d(R, layout), layout), R)
    x = torch.randn(16, 6, generator=torch.Generator().manual_seed(1), dtype=DT)
    x_cols = x.reshape(-1, 3, 2).transpose(-1, -2).reshape(-1, 6)
    torch.testing.assert_close(rot.rot6d_to_rotmat(x, layout="spin"), rot.rot6d_to_rotmat(x_cols))
    with pytest.raises(ValueError, match="layout"):
        rot.rot6d_to_rotmat(x, layout="rows")  # type: ignore[arg-type]


def test_rodrigues_forms_agree_with_roma() -> None:
    r = _rotvecs(64)
    ref = roma.rotvec_to_rotmat(r)
    for form in ("one_minus_cos", "half_angle"):
        torch.testing.assert_close(rot.axis_angle_to_rotmat(r, form=form), ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(rot.rotmat_to_axis_angle(ref), roma.rotmat_to_rotvec(ref), atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="form"):
        rot.axis_angle_to_rotmat(r, form="cos")  # type: ignore[arg-type]


def test_branch_free_under_vmap_and_grad() -> None:
    r = _rotvecs(12).reshape(3, 4, 3)
    for form in ("one_minus_cos", "half_angle"):
        torch.testing.assert_close(vmap(lambda x, f=form: rot.axis_angle_to_rotmat(x, form=f))(r), rot.axis_angle_to_rotmat(r, form=form))
    R = rot.axis_angle_to_rotmat(r)
    torch.testing.assert_close(vmap(rot.rotmat_to_axis_angle)(R), rot.rotmat_to_axis_angle(R))
    x = torch.randn(3, 4, 6, dtype=DT)
    for layout in ("columns", "spin"):
        torch.testing.assert_close(vmap(lambda v, lay=layout: rot.rot6d_to_rotmat(v, lay))(x), rot.rot6d_to_rotmat(x, layout))
    g = torch.func.grad(lambda v: rot.axis_angle_to_rotmat(v, form="half_angle").sum())(torch.zeros(3, dtype=DT))
    assert torch.isfinite(g).all()
