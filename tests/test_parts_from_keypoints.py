"""everybody.data.parts_from_keypoints on stick figures drawn from keypoints (fast, no body model)."""

from __future__ import annotations

import numpy as np
import pytest

from everybody.data.parts_from_keypoints import PART_NAMES, PartsConfig, parts_from_keypoints

HEAD, TORSO, LARM, RARM, LLEG, RLEG = 1, 2, 3, 4, 5, 6

# A frontal figure in a 200 x 260 image (x right, y down); the subject faces the camera, so the
# subject's left is on the image's right.
FIGURE = {
    0: (100, 30), 1: (106, 24), 2: (94, 24), 3: (112, 28), 4: (88, 28),  # nose, eyes, ears
    5: (125, 62), 6: (75, 62),  # shoulders
    7: (150, 95), 8: (50, 95),  # elbows (arms spread)
    9: (170, 125), 10: (30, 125),  # wrists
    11: (115, 135), 12: (85, 135),  # hips
    13: (122, 185), 14: (78, 185),  # knees
    15: (126, 235), 16: (74, 235),  # ankles
}
H, W = 260, 200


def _kp(points: dict[int, tuple[float, float]] = FIGURE, v: float = 2.0) -> np.ndarray:
    kp = np.zeros((17, 3))
    for k, (x, y) in points.items():
        kp[k] = (x, y, v)
    return kp


def _grid() -> tuple[np.ndarray, np.ndarray]:
    i, j = np.mgrid[0:H, 0:W]
    return j + 0.5, i + 0.5  # pixel centres (FORMAT.md)


def _capsule(x: np.ndarray, y: np.ndarray, a, b, r: float) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / max(d @ d, 1e-9), 0, 1)
    return np.hypot(x - a[0] - t * d[0], y - a[1] - t * d[1]) <= r


def _draw(points: dict[int, tuple[float, float]] = FIGURE, legs: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette and true labels of a figure: capsule limbs, neck and head, a filled torso quad.

    Roughly anatomical: the keypoints are joint centres, so the torso's top edge is above the
    shoulder joints and its corners inside them (the deltoid belongs to the arm).
    """
    from matplotlib.path import Path as MPath

    x, y = _grid()
    lab = np.zeros((H, W), np.uint8)
    P = {k: np.array(v, float) for k, v in points.items()}
    sh_l, sh_r = np.array(FIGURE[5], float), np.array(FIGURE[6], float)
    quad = MPath([sh_l + (-8, -8), sh_r + (8, -8), P[12] + (-8, 6), P[11] + (8, 6)])
    torso = quad.contains_points(np.stack([x.ravel(), y.ravel()], 1)).reshape(H, W)
    lab[torso] = TORSO
    lab[_capsule(x, y, (100, 58), (100, 40), 8) & (lab == 0)] = HEAD  # neck
    lab[_capsule(x, y, (100, 22), (100, 30), 16) & (lab == 0)] = HEAD
    for part, chain in ((LARM, (5, 7, 9)), (RARM, (6, 8, 10))):
        a, b, c = (P[k] for k in chain)
        m = _capsule(x, y, a, b, 9) | _capsule(x, y, b, c, 7) | _capsule(x, y, c, c + 0.4 * (c - b), 7)
        lab[m & ((lab != TORSO) | _capsule(x, y, b, c, 7))] = part  # forearms in front of the torso
    if legs:
        for part, chain in ((LLEG, (11, 13, 15)), (RLEG, (12, 14, 16))):
            a, b, c = (P[k] for k in chain)
            m = _capsule(x, y, a, b, 11) | _capsule(x, y, b, c, 9) | _capsule(x, y, c, c + (8, 6), 7)
            lab[m & ((lab == 0) | (y > max(a[1], 130)))] = part
    return lab > 0, lab


def _iou(pred: np.ndarray, true: np.ndarray, k: int) -> float:
    u = np.count_nonzero((pred == k) | (true == k))
    return np.count_nonzero((pred == k) & (true == k)) / u if u else 1.0


def _label_at(lab: np.ndarray, x: float, y: float) -> int:
    return int(lab[int(y), int(x)])


def test_stick_figure_parts() -> None:
    sil, true = _draw()
    pred = parts_from_keypoints(sil, _kp())
    assert pred.shape == (H, W) and pred.dtype == np.uint8
    assert np.array_equal(pred > 0, sil)  # every silhouette pixel labelled, nothing else
    P = {k: np.array(v) for k, v in FIGURE.items()}
    mid = lambda a, b: (P[a] + P[b]) / 2  # noqa: E731
    assert _label_at(pred, *mid(5, 7)) == LARM and _label_at(pred, *mid(7, 9)) == LARM
    assert _label_at(pred, *mid(6, 8)) == RARM and _label_at(pred, *mid(8, 10)) == RARM
    assert _label_at(pred, *mid(11, 13)) == LLEG and _label_at(pred, *mid(13, 15)) == LLEG
    assert _label_at(pred, *mid(12, 14)) == RLEG and _label_at(pred, *mid(14, 16)) == RLEG
    assert _label_at(pred, *(P[9] + 0.3 * (P[9] - P[7]))) == LARM  # hand
    assert _label_at(pred, *(P[15] + (6, 5))) == LLEG  # foot
    assert _label_at(pred, 100, 100) == TORSO and _label_at(pred, *P[0]) == HEAD
    assert _label_at(pred, 100, 47) == HEAD  # the neck belongs to the head
    for k in range(1, 7):
        assert _iou(pred, true, k) > 0.75, (PART_NAMES[k], _iou(pred, true, k))


def test_waist_cut_portrait_has_no_legs() -> None:
    sil, true = _draw(legs=False)
    sil[150:] = False  # the photo ends below the hips
    pts = {k: v for k, v in FIGURE.items() if k <= 12}  # knees and ankles unknown (v = 0)
    pred = parts_from_keypoints(sil, _kp(pts))
    assert not np.isin(pred, [LLEG, RLEG]).any()
    assert np.array_equal(pred > 0, sil)
    assert _label_at(pred, 100, 120) == TORSO and _label_at(pred, 100, 137) == TORSO
    assert _label_at(pred, 160, 110) == LARM


def test_chest_cut_portrait_without_hips() -> None:
    sil, _ = _draw(legs=False)
    sil[110:] = False
    pts = {k: v for k, v in FIGURE.items() if k <= 10}
    pred = parts_from_keypoints(sil, _kp(pts))
    assert not np.isin(pred, [LLEG, RLEG]).any() and np.array_equal(pred > 0, sil)
    assert _label_at(pred, 100, 95) == TORSO and _label_at(pred, *FIGURE[0]) == HEAD
    assert _label_at(pred, 150, 95) == LARM and _label_at(pred, 50, 95) == RARM


def test_unknown_keypoints_are_ignored() -> None:
    sil, true = _draw()
    kp = _kp()
    kp[[9, 10], 2] = 0  # wrists unknown...
    kp[[9, 10], :2] = (5.0, 5.0)  # ...whatever their coordinates say
    kp[3, :] = (1e6, -1e6, 0)
    pred = parts_from_keypoints(sil, kp)
    assert _label_at(pred, 160, 110) == LARM and _label_at(pred, 40, 110) == RARM  # forearms still arms
    assert _label_at(pred, 100, 100) == TORSO and pred[5, 5] == 0
    for k in (HEAD, TORSO, LLEG, RLEG):
        assert _iou(pred, true, k) > 0.7
    kp_nan = _kp()
    kp_nan[13] = (np.nan, np.nan, 2)  # non-finite: treated as unknown
    pred2 = parts_from_keypoints(sil, kp_nan)
    assert _label_at(pred2, *FIGURE[15]) == LLEG and np.array_equal(pred2 > 0, sil)


def test_left_right_follow_the_keypoints() -> None:
    sil, _ = _draw()
    kp = _kp()
    swapped = kp.copy()
    for a, b in ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16)):
        swapped[[a, b]] = kp[[b, a]]
    p1, p2 = parts_from_keypoints(sil, kp), parts_from_keypoints(sil, swapped)
    lut = np.array([0, 1, 2, 4, 3, 6, 5], np.uint8)
    assert np.mean(lut[p1] == p2) > 0.98


def test_keypoints_outside_the_image_and_big_offsets() -> None:
    sil, _ = _draw()
    kp = _kp()
    kp[:, 0] += 1000.0  # the whole skeleton far to the right: still a labelling, no crash
    pred = parts_from_keypoints(sil, kp)
    assert np.array_equal(pred > 0, sil) and pred.dtype == np.uint8
    # a figure cut by the image border, ankles below the image
    sil2, _ = _draw()
    sil2 = sil2[:210]
    pred2 = parts_from_keypoints(sil2, _kp())
    assert pred2.shape == (210, W) and _label_at(pred2, *(0.7 * np.array(FIGURE[13]) + 0.3 * np.array(FIGURE[15]))) == LLEG


def test_no_keypoints_labels_everything_torso() -> None:
    sil, _ = _draw()
    pred = parts_from_keypoints(sil, np.zeros((17, 3)))
    assert np.array_equal(pred, np.where(sil, TORSO, 0).astype(np.uint8))


def test_only_face_keypoints() -> None:
    sil, _ = _draw()
    pts = {k: v for k, v in FIGURE.items() if k <= 4}
    pred = parts_from_keypoints(sil, _kp(pts))
    assert _label_at(pred, *FIGURE[0]) == HEAD and _label_at(pred, 123, 200) == TORSO
    assert np.array_equal(pred > 0, sil)


def test_empty_and_tiny_silhouettes() -> None:
    assert not parts_from_keypoints(np.zeros((30, 40), bool), _kp()).any()
    one = np.zeros((300, 300), bool)
    one[100, 100] = True
    pred = parts_from_keypoints(one, _kp())
    assert pred[100, 100] in range(1, 7) and np.count_nonzero(pred) == 1


def test_occluded_limb_yields_to_the_torso() -> None:
    """An arm behind the body (v = 1) crossing the torso does not cut it; a visible one does."""
    pts = dict(FIGURE)
    pts[7], pts[9] = (110, 95), (90, 118)  # left forearm folded across the belly
    sil, _ = _draw(pts)
    kp = _kp(pts)
    front = parts_from_keypoints(sil, kp)
    kp[[7, 9], 2] = 1
    behind = parts_from_keypoints(sil, kp)
    on_belly = (100, 108)
    assert _label_at(front, *on_belly) == LARM
    assert _label_at(behind, *on_belly) == TORSO


def test_input_validation_and_dtypes() -> None:
    sil, _ = _draw()
    with pytest.raises(ValueError, match="silhouette"):
        parts_from_keypoints(np.zeros((2, 3, 4)), _kp())
    with pytest.raises(ValueError, match="keypoints"):
        parts_from_keypoints(sil, np.zeros((17, 2)))
    a = parts_from_keypoints(sil.astype(np.uint8) * 255, _kp().astype(np.float32))
    b = parts_from_keypoints(sil, _kp())
    assert np.array_equal(a, b)
    assert np.array_equal(parts_from_keypoints(sil, _kp(), PartsConfig()), b)


def test_large_image_is_fast_enough() -> None:
    """A 4x upscaled figure (1040 x 800): same labels, computed on the silhouette's box only."""
    sil, _ = _draw()
    big = np.kron(sil, np.ones((4, 4), bool))
    kp = _kp()
    kp[:, :2] *= 4
    pred = parts_from_keypoints(big, kp)
    small = parts_from_keypoints(sil, _kp())
    assert np.mean(pred[2::4, 2::4] == small) > 0.97
