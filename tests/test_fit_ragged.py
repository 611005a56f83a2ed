"""Fitting batches that mix image sizes, part masks and silhouettes, and people cut by the frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from everybody import regressor as reg
from everybody.data import Dataset, DatasetWriter, load_batch, read_fits
from everybody.fit import FitConfig, QStepConfig, build_targets, fit_dataset
from everybody.fit.objective import Objective, Targets
from everybody.fit.recover import RecoveryConfig
from everybody.fit.targets import _inside_image
from everybody.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Four items of one synthetic split re-written at other sizes: 128 px parts, a 2.5x upscale
    (a silhouette), a wide canvas, and a crop cut at the waist."""
    src = tmp_path_factory.mktemp("src") / "s"
    generate(src, split="standard", n=4, seed=11, config=SynthConfig(image_size=128, batch_size=4), progress=False)
    ds = Dataset(src)
    root = tmp_path_factory.mktemp("mixed") / "d"
    from PIL import Image

    with DatasetWriter(root) as w:
        for i in range(4):
            it = ds.item(i)
            lab = ds.load_mask(i)[0]
            kp, K = it.keypoints.copy(), it.K.copy()
            if i == 1:  # 320 x 320, silhouette only
                s = 2.5
                lab = np.asarray(Image.fromarray(lab).resize((320, 320), Image.NEAREST))
                lab = np.where(lab > 0, 255, 0).astype(np.uint8)
                kp[:, :2] *= s
                K[:2] *= s
            elif i == 2:  # placed in a 400 x 200 canvas
                canvas = np.zeros((200, 400), np.uint8)
                canvas[40:168, 100:228] = lab
                lab = canvas
                kp[:, 0] += 100
                kp[:, 1] += 40
                K[0, 2] += 100
                K[1, 2] += 40
            elif i == 3:  # cut below the hips: rows >= 70 are gone
                lab = lab[:70]
                cut = kp[:, 1] >= 70
                kp[cut] = 0
            H, W = lab.shape
            w.add(it.stem, kp, None, W, H, K=K, mask=lab)
    return root


def test_mixed_batch_fits_every_item(mixed, tmp_path):
    cfg = FitConfig(method="smplify", q_step=QStepConfig(iters=3, lr=1e-2), recovery=RecoveryConfig(iters=2))
    summary = fit_dataset(mixed, tmp_path / "f", cfg, batch_size=4, progress=False)
    assert [it["status"] for it in summary["items"]] == ["ok"] * 4, summary["items"]
    fits = read_fits(tmp_path / "f")
    ds = Dataset(mixed)
    for i, stem in enumerate(ds.stems):
        assert np.allclose(fits.load(stem)["K"], ds.K[i], atol=1e-4)  # the image's own camera is written


def test_targets_of_a_mixed_batch(mixed):
    ds = Dataset(mixed)
    batch = load_batch(ds, [0, 1, 2, 3], ragged=True)
    assert isinstance(batch["mask"], list)
    t = build_targets(batch, reg.load_default(), 64, "cpu")
    assert t.masks.shape == (4, 6, 64, 64)
    assert t.silhouette.tolist() == [False, True, False, False]
    assert t.fg[1].sum() > 0 and t.masks[1].sum() == 0
    assert t.valid is None or bool((t.valid[0] == 1).all())


def test_crop_pixels_outside_the_image_are_unknown():
    boxes = torch.tensor([[64.0, 64.0, 100.0], [64.0, 120.0, 100.0]])  # the second hangs off the bottom
    valid = _inside_image(boxes, torch.tensor([[128, 128], [128, 128]]), 10)
    assert valid.shape == (2, 1, 10, 10)
    assert bool((valid[0] == 1).all())
    assert valid[1, 0, :, 0].tolist() == [1.0] * 6 + [0.0] * 4  # row centres 75..165: below y = 128 unknown


def test_large_images_are_fitted_in_normalised_pixels(mixed):
    ds = Dataset(mixed)
    batch = load_batch(ds, [1], ragged=True)
    batch["keypoints"][..., :2] *= 8  # a 2560 px photo
    batch["bbox"] *= 8
    batch["K"][:, :2] *= 8
    batch["size"] *= 8
    t = build_targets(batch, reg.load_default(), 64, "cpu")
    assert float(t.pixel_scale[0]) < 1 and float(t.boxes[0, 2]) == pytest.approx(320.0, rel=1e-4)
    assert torch.allclose(t.image_K(), batch["K"].float(), rtol=1e-5)
    assert torch.allclose(t.keypoints[..., :2] / t.pixel_scale[:, None, None], batch["keypoints"][..., :2], rtol=1e-5)


def test_priors_for_a_waist_cut_person():
    """Without hips the torso's lean is held near upright; without legs, the phenotypes stay at
    the prior's mean; people with hips and legs get neither term."""
    import math

    import everybody as eb
    body = eb.body.load("anny", topology="notoes_collapse10pc")
    obj = Objective(body)
    pose = body.zero_pose(2)
    pose[:, 0] = body.upright_orient
    lean = torch.tensor([math.radians(40.0), 0.0, 0.0])  # about the camera's x axis
    import roma

    R = roma.rotvec_to_rotmat(lean) @ roma.rotvec_to_rotmat(pose[1, 0])
    pose[1, 0] = roma.rotmat_to_rotvec(R)
    shape = body.mean_shape(2)
    shape[:, 4] += 0.2  # taller than the prior's mean
    transl = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
    K = torch.tensor([[500.0, 0, 128], [0, 500.0, 128], [0, 0, 1]]).expand(2, 3, 3)
    kp = torch.zeros(2, 17, 3)
    t = Targets(keypoints=kp, K=K, boxes=torch.tensor([[128.0, 128, 200]] * 2), proxy=torch.zeros(2, 24, 8, 8),
                hips_unseen=torch.tensor([True, True]), legs_unseen=torch.tensor([True, False]))  # fmt: skip
    terms = obj.terms(pose, shape, transl, t, use_shape_loss=False)
    assert float(terms["upright"][0]) < 1e-4  # standing straight: inside the tolerance
    assert float(terms["upright"][1]) == pytest.approx(math.radians(30.0) ** 2, rel=0.15)
    assert float(terms["unseen_shape"][0]) == pytest.approx((0.2 / 0.05) ** 2, rel=1e-3)
    assert float(terms["unseen_shape"][1]) == 0.0
    none = Targets(keypoints=kp, K=K, boxes=t.boxes, proxy=t.proxy)
    assert "upright" not in obj.terms(pose, shape, transl, none, use_shape_loss=False)
