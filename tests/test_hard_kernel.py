"""The z-buffer kernel (``render.hard_kernel``) against the PyTorch reference rasteriser."""

from __future__ import annotations

import pytest
import torch

from everybody.render.hard import hard_part_labels, kernel_unavailable, rasterize

pytestmark = pytest.mark.skipif(kernel_unavailable(torch.device("cpu")) is not None, reason="warp kernel unavailable")


def _posed(body, B: int, seed: int = 0, depth: float = 3.0):
    g = torch.Generator().manual_seed(seed)
    pose = 0.35 * torch.randn(B, 22, 3, generator=g)
    pose[:, 0] = body.upright_orient
    out = body(pose, body.mean_shape(B))
    return out.vertices + torch.tensor([0.0, 0.0, depth])


def _project(v: torch.Tensor, f: float, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    H, W = size
    return v[..., :2] / v[..., 2:] * f + torch.tensor([W / 2, H / 2]), v[..., 2]


@pytest.mark.parametrize("cull", [False, True])
@pytest.mark.parametrize("size,f", [((96, 80), 150.0), ((700, 600), 1100.0)])
def test_kernel_equals_reference(anny_full, cull, size, f):
    v = _posed(anny_full, 2)
    pix, z = _project(v, f, size)
    ref = rasterize(pix, z, anny_full.faces, size, cull_backfaces=cull, backend="torch")
    ker = rasterize(pix, z, anny_full.faces, size, cull_backfaces=cull, backend="kernel")
    assert (ker[0] >= 0).any()
    assert torch.equal(ref[0], ker[0])
    assert torch.allclose(ref[1], ker[1], atol=1e-6) and torch.equal(ref[2], ker[2])


def test_kernel_degenerate_offscreen_and_behind(anny_coarse):
    """Zero-area faces, faces behind the camera, off-screen vertices, an empty image, float64."""
    size = (64, 64)
    v = _posed(anny_coarse, 3, seed=1)
    v[1, :, 2] -= 4.0  # the second body straddles the camera plane
    v[2, :, 0] += 50.0  # the third lies far off-screen
    pix, z = _project(v, 90.0, size)
    faces = anny_coarse.faces.clone()
    faces[:50, 1] = faces[:50, 0]  # degenerate
    for dtype in (torch.float32, torch.float64):
        ref = rasterize(pix.to(dtype), z.to(dtype), faces, size, backend="torch")
        ker = rasterize(pix.to(dtype), z.to(dtype), faces, size, backend="kernel")
        assert torch.equal(ref[0], ker[0]) and ker[1].dtype == dtype
        assert torch.allclose(ref[1], ker[1], atol=1e-9) and torch.equal(ref[2], ker[2])
    assert bool((ker[0][2] == -1).all())
    empty = rasterize(pix[:, :0], z[:, :0], faces[:0], size, backend="kernel")
    assert bool((empty[0] == -1).all())


def test_part_labels_default_backend(anny_coarse):
    size = (80, 80)
    pix, z = _project(_posed(anny_coarse, 1, seed=2), 120.0, size)
    a = hard_part_labels(pix, z, anny_coarse.faces, anny_coarse.face_parts, size)
    faces, parts = anny_coarse.faces, anny_coarse.face_parts
    fi, _, _ = rasterize(pix, z, faces, size, backend="torch")
    lut = torch.cat([torch.zeros(1, dtype=torch.long), parts.long() + 1])
    assert torch.equal(a.long(), lut[(fi + 1).reshape(-1)].view(fi.shape))


def test_bad_backend_is_refused(anny_coarse):
    pix, z = _project(_posed(anny_coarse, 1), 50.0, (16, 16))
    with pytest.raises(ValueError, match="backend"):
        rasterize(pix, z, anny_coarse.faces, (16, 16), backend="cuda-magic")
