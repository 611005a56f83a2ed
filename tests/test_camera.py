"""Tests of everybody.camera: the projection and its near plane, crop boxes, crop intrinsics, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from everybody.camera import NEAR_PLANE, crop_box_from_bbox, crop_intrinsics, project

DT = torch.float64


def _rng(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _K(fx, fy, cx, cy, skew=0.0) -> torch.Tensor:
    return torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=DT)


def _image_to_crop(pix: torch.Tensor, box: torch.Tensor, crop: float) -> torch.Tensor:
    """Full-image pixels -> crop pixels of box (cx, cy, size) (FORMAT.md's corner-origin pixels)."""
    size = box[..., None, 2:3]
    return (pix - box[..., None, :2] + size / 2) * (crop / size)


def test_project_pixel_convention() -> None:
    W, H = 640, 480
    pix, depth = project(torch.tensor([[[0.0, 0.0, 2.0], [0.5, -0.25, 2.0]]], dtype=DT), _K(500.0, 500.0, W / 2, H / 2))
    # optical axis hits the image centre (W/2, H/2) in corner-origin pixels
    torch.testing.assert_close(pix[0, 0], torch.tensor([320.0, 240.0], dtype=DT))
    # x right, y down
    torch.testing.assert_close(pix[0, 1], torch.tensor([320.0 + 125.0, 240.0 - 62.5], dtype=DT))
    torch.testing.assert_close(depth, torch.tensor([[2.0, 2.0]], dtype=DT))


def test_project_matches_homogeneous_and_batch() -> None:
    g = _rng(1)
    B, N = 4, 10
    K = torch.stack([_K(500 + 500 * float(torch.rand(1, generator=g)), 700.0, 100.0, 80.0, skew=0.5 * b) for b in range(B)])
    X = torch.randn(B, N, 3, generator=g, dtype=DT) + torch.tensor([0, 0, 5.0], dtype=DT)
    pix, depth = project(X, K)
    hom = torch.einsum("bij,bnj->bni", K, X)
    torch.testing.assert_close(pix, hom[..., :2] / hom[..., 2:])
    torch.testing.assert_close(depth, X[..., 2])
    for b in range(B):  # batched equals item by item, with a (3, 3) K
        torch.testing.assert_close(project(X[b : b + 1], K[b])[0][0], pix[b])


def test_near_plane() -> None:
    """Points at or behind the near plane are projected as if at depth NEAR_PLANE: finite pixels,
    the true depth returned; points in front of it are untouched."""
    K = _K(100.0, 100.0, 0.0, 0.0)
    X = torch.tensor([[[1.0, 1.0, 0.0], [1.0, -2.0, -3.0], [1.0, 1.0, NEAR_PLANE / 2], [1.0, 1.0, 2 * NEAR_PLANE]]], dtype=DT)
    pix, depth = project(X, K)
    assert torch.isfinite(pix).all()
    torch.testing.assert_close(pix[0, :3], 100.0 * X[0, :3, :2] / NEAR_PLANE)
    torch.testing.assert_close(pix[0, 3], 100.0 * X[0, 3, :2] / (2 * NEAR_PLANE))
    torch.testing.assert_close(depth, X[..., 2])
    assert project(X, K, near=1e-2)[0][0, 3].abs().max() == pytest.approx(100.0 / 1e-2)


def test_project_bad_shapes() -> None:
    with pytest.raises(ValueError, match="points"):
        project(torch.zeros(5, 3), _K(1.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="K"):
        project(torch.zeros(2, 5, 3), torch.zeros(3, 3, 3))


def test_crop_intrinsics_project_to_crop_pixels() -> None:
    g = _rng(4)
    B, N, crop = 5, 20, 256
    box = torch.stack(
        [
            torch.rand(B, generator=g, dtype=DT) * 600,
            torch.rand(B, generator=g, dtype=DT) * 400,
            torch.rand(B, generator=g, dtype=DT) * 300 + 50,
        ],
        -1,
    )
    K = torch.stack([_K(800.0, 820.0, 320.0, 240.0, skew=1.5)] * B)
    X = torch.randn(B, N, 3, generator=g, dtype=DT) + torch.tensor([0, 0, 4.0], dtype=DT)
    full, _ = project(X, K)
    Kc = crop_intrinsics(K, box, crop)
    cropped, _ = project(X, Kc)
    torch.testing.assert_close(cropped, _image_to_crop(full, box, crop))
    # the box's corners are the crop's corners
    corner = box[:, None, :2] - box[:, None, 2:] / 2
    torch.testing.assert_close(_image_to_crop(corner, box, crop), torch.zeros(B, 1, 2, dtype=DT))
    # a (3, 3) K is shared by the batch
    torch.testing.assert_close(crop_intrinsics(K[0], box, crop), Kc)


def test_crop_boxes() -> None:
    bbox = torch.tensor([[10.0, 20.0, 100.0, 50.0], [0.0, 0.0, 30.0, 60.0]])
    torch.testing.assert_close(
        crop_box_from_bbox(bbox, 1.2), torch.tensor([[60.0, 45.0, 120.0], [15.0, 30.0, 72.0]])
    )
    assert math.isclose(float(crop_box_from_bbox(torch.tensor([0.0, 0.0, 2.0, 1.0]), 1.0)[2]), 2.0)
    with pytest.raises(ValueError, match="bbox"):
        crop_box_from_bbox(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="box"):
        crop_intrinsics(torch.eye(3)[None], torch.zeros(1, 4), 10)


def test_gradients_flow() -> None:
    g = _rng(5)
    X = torch.randn(1, 7, 3, generator=g, dtype=DT) * 0.1
    t = torch.tensor([[0.0, 0.0, 5.0]], dtype=DT, requires_grad=True)
    pix, _ = project(X + t[:, None], _K(500.0, 500.0, 0.0, 0.0))
    pix.sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    # gradcheck of the projection and of the crop intrinsics
    Xg = (X + torch.tensor([0.0, 0.0, 3.0], dtype=DT)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: project(x, _K(300.0, 310.0, 64.0, 48.0, skew=2.0))[0], (Xg,))
    box = torch.tensor([[100.0, 100.0, 200.0]], dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda b: crop_intrinsics(torch.eye(3, dtype=DT)[None] * 3, b, 64.0), (box,)
    )
