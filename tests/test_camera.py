"""Tests of everybody.camera: conventions, round trips, crop/full-image consistency, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from everybody.camera import (
    Perspective,
    WeakPerspective,
    crop_box_from_bbox,
    crop_box_from_keypoints,
    crop_intrinsics,
    crop_to_image,
    crop_to_normalized,
    image_to_crop,
    intrinsics,
    normalized_to_crop,
    perspective_to_weak,
    uncrop_intrinsics,
    weak_to_perspective_translation,
)

DT = torch.float64


def _rng(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rotation(B: int, g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(B, 3, 3, generator=g, dtype=DT))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    det = torch.linalg.det(q)
    q[:, :, 0] *= det[:, None]
    return q


def test_weak_perspective_formula_and_pixels() -> None:
    cam = torch.tensor([[0.5, 0.1, -0.2]], dtype=DT)
    X = torch.tensor([[[0.2, 0.4, 3.0], [-1.0, 0.0, -2.0]]], dtype=DT)
    wp = WeakPerspective(cam)
    xn = wp.project(X)
    # SPIN convention: s * (X + t), depth ignored
    expected = torch.tensor([[[0.5 * 0.3, 0.5 * 0.2], [0.5 * -0.9, 0.5 * -0.2]]], dtype=DT)
    torch.testing.assert_close(xn, expected)
    # [-1, 1] spans the crop: -1 -> 0 (top-left corner), +1 -> crop_size
    torch.testing.assert_close(
        normalized_to_crop(torch.tensor([-1.0, 0.0, 1.0]), 224), torch.tensor([0.0, 112.0, 224.0])
    )
    torch.testing.assert_close(crop_to_normalized(wp.project_crop(X, 224), 224), xn)
    box = torch.tensor([[300.0, 200.0, 150.0]], dtype=DT)
    torch.testing.assert_close(wp.project_image(X, box), crop_to_image(wp.project_crop(X, 224), box, 224))
    torch.testing.assert_close(wp.project_image(X, box)[0, 0], box[0, :2] + xn[0, 0] * 75.0)


def test_perspective_pixel_convention() -> None:
    W, H = 640, 480
    K = intrinsics(500.0, 500.0, W / 2, H / 2).to(DT)
    cam = Perspective(K=K)
    pix, depth = cam.project(torch.tensor([[[0.0, 0.0, 2.0], [0.5, -0.25, 2.0]]], dtype=DT))
    # optical axis hits the image centre (W/2, H/2) in corner-origin pixels
    torch.testing.assert_close(pix[0, 0], torch.tensor([320.0, 240.0], dtype=DT))
    # x right, y down
    torch.testing.assert_close(pix[0, 1], torch.tensor([320.0 + 125.0, 240.0 - 62.5], dtype=DT))
    torch.testing.assert_close(depth, torch.tensor([[2.0, 2.0]], dtype=DT))


def test_perspective_R_t_and_batch() -> None:
    g = _rng(1)
    B, N = 4, 10
    R = _rotation(B, g)
    t = torch.randn(B, 3, generator=g, dtype=DT) + torch.tensor([0, 0, 5.0], dtype=DT)
    K = intrinsics(
        torch.rand(B, generator=g, dtype=DT) * 500 + 500, torch.full((B,), 700.0, dtype=DT), 100.0, 80.0
    )
    X = torch.randn(B, N, 3, generator=g, dtype=DT)
    cam = Perspective(K=K, R=R, t=t)
    Xc = cam.to_camera(X)
    torch.testing.assert_close(Xc, torch.einsum("bij,bnj->bni", R, X) + t[:, None])
    pix, depth = cam.project(X)
    hom = torch.einsum("bij,bnj->bni", K, Xc)
    torch.testing.assert_close(pix, hom[..., :2] / hom[..., 2:])
    torch.testing.assert_close(depth, Xc[..., 2])
    # batched equals item by item
    for b in range(B):
        pb, _ = Perspective(K=K[b], R=R[b : b + 1], t=t[b : b + 1]).project(X[b : b + 1])
        torch.testing.assert_close(pb[0], pix[b])


def test_zero_depth_is_finite() -> None:
    pix, _ = Perspective(K=intrinsics(100.0, 100.0, 0.0, 0.0)).project(torch.tensor([[[1.0, 1.0, 0.0]]]))
    assert torch.isfinite(pix).all()


def test_weak_perspective_round_trip() -> None:
    g = _rng(2)
    cam = torch.stack(
        [
            torch.rand(8, generator=g, dtype=DT) + 0.3,
            torch.randn(8, generator=g, dtype=DT),
            torch.randn(8, generator=g, dtype=DT),
        ],
        -1,
    )
    t = weak_to_perspective_translation(cam, 5000.0, 224)
    torch.testing.assert_close(t[:, 2], 2 * 5000.0 / (224 * cam[:, 0]))
    torch.testing.assert_close(perspective_to_weak(t, 5000.0, 224), cam)
    # per-item focal
    f = torch.linspace(500, 6000, 8, dtype=DT)
    torch.testing.assert_close(perspective_to_weak(weak_to_perspective_translation(cam, f, 256), f, 256), cam)


def test_weak_equals_perspective_for_far_object() -> None:
    g = _rng(3)
    B, N, crop = 3, 50, 224
    X = 0.5 * torch.randn(B, N, 3, generator=g, dtype=DT)  # a ~1 m body
    cam = torch.tensor([[0.9, 0.05, -0.1], [1.1, -0.2, 0.0], [0.7, 0.0, 0.3]], dtype=DT)
    weak = WeakPerspective(cam).project_crop(X, crop)
    persp, depth = WeakPerspective(cam).to_perspective(5000.0, crop).project(X)
    assert (depth > 0).all()
    # t_z ~ 40-65 m: relative depth variation ~ 1 %, so pixels agree to ~ 1 % of the crop
    assert (weak - persp).abs().max() < 0.02 * crop
    # exact for points in the z = 0 plane
    Xf = X.clone()
    Xf[..., 2] = 0
    torch.testing.assert_close(
        WeakPerspective(cam).project_crop(Xf, crop),
        WeakPerspective(cam).to_perspective(5000.0, crop).project(Xf)[0],
    )
    # and the error shrinks as the focal (distance) grows
    far, _ = WeakPerspective(cam).to_perspective(5e6, crop).project(X)
    assert (weak - far).abs().max() < 1e-3 * crop


def test_crop_image_round_trip_and_intrinsics() -> None:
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
    pix = torch.rand(B, N, 2, generator=g, dtype=DT) * 800
    torch.testing.assert_close(crop_to_image(image_to_crop(pix, box, crop), box, crop), pix)
    # box corners map to crop corners
    corner = box[:, None, :2] - box[:, None, 2:] / 2
    torch.testing.assert_close(image_to_crop(corner, box, crop), torch.zeros(B, 1, 2, dtype=DT))
    torch.testing.assert_close(
        image_to_crop(corner + box[:, None, 2:], box, crop), torch.full((B, 1, 2), float(crop), dtype=DT)
    )

    K = intrinsics(torch.full((B,), 800.0, dtype=DT), torch.full((B,), 820.0, dtype=DT), 320.0, 240.0)
    K[:, 0, 1] = 1.5  # some skew
    X = torch.randn(B, N, 3, generator=g, dtype=DT) + torch.tensor([0, 0, 4.0], dtype=DT)
    full, _ = Perspective(K=K).project(X)
    Kc = crop_intrinsics(K, box, crop)
    cropped, _ = Perspective(K=Kc).project(X)
    torch.testing.assert_close(cropped, image_to_crop(full, box, crop))
    torch.testing.assert_close(uncrop_intrinsics(Kc, box, crop), K)


def test_crop_boxes() -> None:
    bbox = torch.tensor([[10.0, 20.0, 100.0, 50.0], [0.0, 0.0, 30.0, 60.0]])
    torch.testing.assert_close(
        crop_box_from_bbox(bbox, 1.2), torch.tensor([[60.0, 45.0, 120.0], [15.0, 30.0, 72.0]])
    )
    kps = torch.zeros(2, 17, 3)
    kps[0, :3] = torch.tensor(
        [[10.0, 20.0, 2.0], [110.0, 70.0, 1.0], [500.0, 500.0, 0.0]]
    )  # third not labelled
    kps[1, :2] = torch.tensor([[5.0, 5.0, 2.0], [5.0, 5.0, 2.0]])  # degenerate -> min_size
    box = crop_box_from_keypoints(kps, scale=1.0, min_size=4.0)
    torch.testing.assert_close(box, torch.tensor([[60.0, 45.0, 100.0], [5.0, 5.0, 4.0]]))
    with pytest.raises(ValueError, match="no visible keypoint"):
        crop_box_from_keypoints(torch.zeros(1, 17, 3))


def test_gradients_flow() -> None:
    g = _rng(5)
    cam = torch.tensor([[0.8, 0.1, 0.0]], dtype=DT, requires_grad=True)
    X = torch.randn(1, 7, 3, generator=g, dtype=DT, requires_grad=True)
    box = torch.tensor([[100.0, 100.0, 200.0]], dtype=DT, requires_grad=True)
    WeakPerspective(cam).project_image(X, box).sum().backward()
    assert cam.grad is not None and X.grad is not None and box.grad is not None
    t = torch.tensor([[0.0, 0.0, 5.0]], dtype=DT, requires_grad=True)
    pix, _ = Perspective(K=intrinsics(500.0, 500.0, 0.0, 0.0).to(DT), t=t).project(X.detach() * 0.1)
    pix.sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    # gradcheck of the crop intrinsics
    assert torch.autograd.gradcheck(
        lambda b: crop_intrinsics(torch.eye(3, dtype=DT)[None] * 3, b, 64.0), (box,)
    )


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match="cam"):
        WeakPerspective(torch.zeros(3))
    with pytest.raises(ValueError, match="K"):
        Perspective(K=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="box"):
        crop_to_image(torch.zeros(1, 2, 2), torch.zeros(1, 4), 10)
    assert math.isclose(float(crop_box_from_bbox(torch.tensor([0.0, 0.0, 2.0, 1.0]), 1.0)[2]), 2.0)
