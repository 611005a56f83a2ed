"""Tests of everybody.body.keypoints: tables, flips and conversions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from everybody.body import keypoints as kp

SIZES = {"coco": 17, "lsp": 14, "mpii": 16, "body25": 25, "blazepose": 33}


def test_coco_contract_matches_format_md() -> None:
    assert kp.COCO17_NAMES == (
        "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
        "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
        "left_knee", "right_knee", "left_ankle", "right_ankle",
    )  # fmt: skip
    assert len(kp.COCO17_SKELETON) == 19
    assert all(1 <= a <= 17 and 1 <= b <= 17 and a != b for a, b in kp.COCO17_SKELETON)
    assert len({frozenset(p) for p in kp.COCO17_SKELETON}) == 19
    # a few named limbs (1-based): left ankle-knee, shoulders, nose-left eye
    assert (16, 14) in kp.COCO17_SKELETON and (6, 7) in kp.COCO17_SKELETON and (1, 2) in kp.COCO17_SKELETON
    assert kp.skeleton("coco")[0] == (15, 13)
    assert kp.COCO17_FLIP == (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15)


@pytest.mark.parametrize("fmt", sorted(SIZES))
def test_names_and_flip(fmt: str) -> None:
    names = kp.names(fmt)
    assert len(names) == SIZES[fmt] == kp.num_keypoints(fmt)
    assert len(set(names)) == len(names)
    p = kp.flip_indices(fmt)
    assert sorted(p) == list(range(len(names)))
    assert all(p[p[i]] == i for i in range(len(p)))  # involution
    for i, j in enumerate(p):
        a, b = names[i], names[j]
        if "left" in a:
            assert b == a.replace("left", "right")
        elif "right" in a:
            assert b == a.replace("right", "left")
        else:
            assert i == j
    # the skeleton indices are in range
    assert all(0 <= a < len(names) and 0 <= b < len(names) for a, b in kp.skeleton(fmt))


def test_aliases_and_unknown() -> None:
    assert kp.names("OpenPose") == kp.BODY25_NAMES
    assert kp.names("coco17") == kp.COCO17_NAMES
    with pytest.raises(ValueError, match="unknown keypoint format"):
        kp.names("h36m")


def test_known_native_orders() -> None:
    b25 = kp.BODY25_NAMES
    assert b25[1] == "neck" and b25[8] == "mid_hip" and b25[15] == "right_eye" and b25[24] == "right_heel"
    assert kp.LSP14_NAMES[0] == "right_ankle" and kp.LSP14_NAMES[13] == "head_top"
    assert kp.MPII16_NAMES[6] == "pelvis" and kp.MPII16_NAMES[9] == "head_top"
    assert kp.BLAZEPOSE33_NAMES[11] == "left_shoulder" and kp.BLAZEPOSE33_NAMES[32] == "right_foot_index"
    # LSP neck (top of neck) is MPII's upper neck, not OpenPose's neck
    assert kp.mapping("lsp", "mpii")[8] == 12 and kp.mapping("lsp", "body25")[1] == -1


def _random_coco(shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = rng.uniform(0, 500, size=(*shape, 17, 3)).astype(np.float32)
    out[..., 2] = rng.integers(1, 3, size=(*shape, 17))
    return out


def test_coco_body25_round_trip_numpy_and_torch() -> None:
    x = _random_coco((4, 2))
    b25, valid = kp.convert(x, "coco", "body25")
    assert b25.shape == (4, 2, 25, 3) and valid.shape == (25,) and valid.dtype == bool
    assert valid.sum() == 17  # all COCO joints exist in BODY_25
    assert not valid[1] and not valid[8]  # neck, mid_hip are not COCO joints
    assert (b25[..., ~valid, :] == 0).all()
    back, valid_back = kp.convert(b25, "body25", "coco")
    assert valid_back.all()
    np.testing.assert_array_equal(back, x)
    # names match joint by joint
    for j, n in enumerate(kp.BODY25_NAMES):
        if valid[j]:
            np.testing.assert_array_equal(b25[..., j, :], x[..., kp.COCO17_NAMES.index(n), :])

    t = torch.from_numpy(x).requires_grad_(True)
    b25_t, valid_t = kp.convert(t, "coco", "body25")
    assert isinstance(b25_t, torch.Tensor) and valid_t.dtype == torch.bool
    np.testing.assert_array_equal(b25_t.detach().numpy(), b25)
    b25_t.sum().backward()
    assert t.grad is not None and float(t.grad.sum()) == x[..., :].size


@pytest.mark.parametrize("fmt", ["lsp", "mpii", "blazepose"])
def test_round_trip_on_corresponding_joints(fmt: str) -> None:
    x = _random_coco((3,), seed=1)
    y, valid = kp.convert(x, "coco", fmt)
    back, valid_back = kp.convert(y, fmt, "coco")
    shared = [i for i, n in enumerate(kp.COCO17_NAMES) if n in kp.names(fmt)]
    assert valid_back.nonzero()[0].tolist() == shared
    np.testing.assert_array_equal(back[:, shared], x[:, shared])
    assert (back[:, ~valid_back] == 0).all()
    assert valid.sum() == len(shared)


def test_lsp_mpii_share_limbs_and_head() -> None:
    _, valid = kp.convert(np.zeros((14, 3)), "lsp", "mpii")
    assert valid.sum() == 14 and not valid[6] and not valid[7]  # pelvis, thorax missing
    lsp = np.arange(42, dtype=np.float64).reshape(14, 3) + 1
    coco, v = kp.convert(lsp, "lsp", "coco")
    assert v.sum() == 12  # no face points in LSP
    np.testing.assert_array_equal(coco[kp.COCO17_NAMES.index("left_wrist")], lsp[11])


def test_derive_midpoints() -> None:
    x = _random_coco((2,), seed=2)
    x[1, 11, 2] = 0  # left hip unlabelled in item 1
    b25, valid = kp.convert(x, "coco", "body25", derive=True)
    assert valid[1] and valid[8]
    np.testing.assert_allclose(b25[0, 8, :2], (x[0, 11, :2] + x[0, 12, :2]) / 2)
    assert b25[0, 8, 2] == min(x[0, 11, 2], x[0, 12, 2])
    assert (b25[1, 8] == 0).all()  # one hip missing -> derived point missing
    np.testing.assert_allclose(b25[:, 1, :2], (x[:, 5, :2] + x[:, 6, :2]) / 2, rtol=1e-6)
    bt, _ = kp.convert(torch.from_numpy(x), "coco", "body25", derive=True)
    np.testing.assert_allclose(bt.numpy(), b25, rtol=1e-6)


def test_flip_keypoints() -> None:
    x = _random_coco((2,), seed=3)
    x[0, 3] = 0  # a missing joint stays (0, 0, 0)
    f = kp.flip(x, "coco", width=640)
    np.testing.assert_allclose(f[..., 0][f[..., 2] > 0], (640 - x[..., kp.COCO17_FLIP, 0])[f[..., 2] > 0])
    assert (f[0, kp.COCO17_FLIP[3]] == 0).all()
    np.testing.assert_allclose(kp.flip(f, "coco", width=640), x, rtol=1e-5)
    ft = kp.flip(torch.from_numpy(x), "coco", width=640)
    np.testing.assert_allclose(ft.numpy(), f)


def test_convert_rejects_wrong_count() -> None:
    with pytest.raises(ValueError, match="expected 17 coco keypoints"):
        kp.convert(np.zeros((16, 3)), "coco", "lsp")
