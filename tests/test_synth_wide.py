"""The wide synthetic world (poses_wide, occluders, SynthConfig(poses="wide")) and the standard
world's invariance: small, CPU, deterministic."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
from typer.testing import CliRunner

import everybody as eb
from everybody.benchmark import dataset_dir
from everybody.camera import project
from everybody.cli import app
from everybody.data import Dataset
from everybody.render.front import rasterize_front
from everybody.synth import FRAMINGS, SynthConfig, WideConfig, generate
from everybody.synth.occluders import NUM_OCCLUDER_UNIFORMS, OccluderConfig, sample_occluders
from everybody.synth.pose_geometry import dir_elev_plane, dir_flex_abd
from everybody.synth.poses import NUM_POSE_UNIFORMS, PoseSampler, sample_poses
from everybody.synth.poses_wide import (
    MAX_HARD_FACES,
    NUM_WIDE_POSE_UNIFORMS,
    WIDE_FAMILIES,
    WIDE_FAMILY_WEIGHTS,
    WIDE_LIMITS,
    WidePoseSampler,
)

# Fingerprints of 8-item standard-world datasets (64 px, batch 8) made by the code before the
# wide world existed (git HEAD 01b8e98): sha256 of synth.json, and per item: pose family, pose
# rounds, view (yaw, pitch, roll), sum |pose|, sum of the shape phenotypes, transl, focal length,
# mask pixels, keypoint visibilities. The standard world must keep drawing the same bodies,
# cameras and annotations. (Floats are compared to 1e-3: the body model's skinning may round
# differently in the last float bit on other code paths; everything this module samples is exact.)
STANDARD_FINGERPRINTS: dict[tuple[str, int], tuple[str, list[list]]] = {
    ("standard", 2): (
        "b679276ad3341832b9b9597e292a5d87d8548fae8e507cc2499103bf7f1d51b5",
        [
            ["standing", 1, [45.9353, -6.2094, 0.3091], 8.7233, 2.8117, [0.5584, -0.0334, 3.5318], 105.799, 322, "22101212222222222"],
            ["bending", 1, [-86.6753, -9.9129, 5.2015], 12.6016, 3.5654, [-0.2615, -0.2379, 2.5933], 95.914, 573, "22212122222122222"],
            ["standing", 1, [147.0594, -5.017, -1.3776], 11.1196, 2.9009, [-0.3328, -0.2609, 2.9642], 77.775, 438, "22121222221222222"],
            ["walking", 3, [-81.338, -9.5912, -4.9383], 9.9508, 2.5771, [0.2559, -0.0593, 3.9132], 145.704, 531, "22212101222122222"],
            ["bending", 3, [-63.6768, -12.908, 1.8183], 14.5366, 3.6353, [0.2746, -0.1678, 5.5147], 167.262, 445, "21212122222122222"],
            ["sitting", 1, [76.8374, 7.1659, 1.2898], 17.2153, 3.1215, [0.3215, 0.0528, 4.6371], 151.463, 414, "22221212222212122"],
            ["sitting", 1, [-131.3566, 9.498, -1.3186], 19.1391, 3.8253, [0.0674, 0.1432, 2.0168], 77.617, 644, "21212121221121122"],
            ["arms_raised", 1, [6.4536, -10.4968, -7.2857], 10.2752, 3.5569, [-0.6658, 0.0918, 3.8082], 86.782, 411, "22221222212222222"],
        ],
    ),
    ("obese", 1): (
        "b3dcdd9ca8f1b68ebcb5e3fb51c7ff1fc8f6be47e389a4fbe024989339b0f4fd",
        [
            ["bending", 1, [37.9738, 11.8661, -5.8075], 15.0527, 3.3393, [0.0945, -0.2731, 2.9383], 142.789, 892, "12121212222212222"],
            ["bending", 1, [130.3763, -14.0205, -4.3311], 15.3797, 2.8721, [-0.0845, -0.398, 1.998], 96.12, 884, "11111112122222222"],
            ["standing", 1, [100.6298, 4.2201, 1.4287], 10.5844, 3.3964, [-0.1841, -0.0013, 5.686], 155.149, 359, "12121212121212222"],
            ["walking", 1, [109.5132, 7.6653, 1.7737], 11.0766, 3.3986, [-0.0159, -0.1241, 4.879], 134.095, 358, "12121212121212122"],
            ["bending", 3, [-38.0588, 5.585, 0.6372], 13.0885, 3.3797, [-0.0898, -0.2936, 3.2405], 152.005, 1063, "21212022222121220"],
            ["bending", 1, [-108.4747, 5.0428, -2.505], 13.0445, 2.9408, [0.0276, -0.0646, 6.3123], 155.908, 321, "11212121212122222"],
            ["sitting", 2, [174.1737, -5.4282, 6.1505], 18.8348, 3.3611, [0.2166, 0.2182, 3.4194], 132.517, 656, "11122211111221122"],
            ["walking", 1, [59.6212, -4.1065, -7.8453], 10.5423, 2.9602, [-0.0642, 0.169, 7.2574], 174.484, 340, "22221212122222222"],
        ],
    ),
}  # fmt: skip
# PoseSampler(model).from_uniforms(torch.rand(16, 160, generator=manual_seed(0))): per pose, the sum of
# |axis-angle| and a fixed random projection (rad), and the families. Not a hash of the bytes: float32
# rounding differs between CPUs (AVX2 vs AVX-512) by ~1e-6, far below what a changed sampler moves.
STANDARD_POSE_ABS = [7.2832, 8.0416, 10.6846, 7.6591, 7.6331, 12.1059, 8.7024, 8.1949, 7.1964, 6.7406, 7.9227,
                     7.0805, 7.5771, 8.5552, 7.4894, 11.3249]  # fmt: skip
STANDARD_POSE_PROJ = [1.8727, 1.3113, 1.996, 1.4889, 1.0117, 1.8204, -0.5159, -0.5154, 2.2167, 0.5305, 1.689,
                      0.5659, 1.3328, 1.5628, 0.2128, -0.1773]  # fmt: skip
STANDARD_POSE_FAMILIES = [1, 1, 1, 0, 0, 3, 0, 1, 0, 0, 0, 0, 1, 1, 1, 4]
SIZE = 64


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _wide(**kw) -> SynthConfig:
    """Small clean wide config; ``kw`` go to WideConfig."""
    return SynthConfig(image_size=SIZE, batch_size=8, clean=True, poses="wide", wide=WideConfig(**kw))


def _params(gt: dict) -> dict:
    p = gt["params"]
    return p if isinstance(p, dict) else json.loads(p)


@pytest.fixture(scope="module")
def model():
    return eb.body.load("anny")


@pytest.fixture(scope="module")
def wide_sampler(model):
    return WidePoseSampler(model)


# ----------------------------------------------------------------------------------------------
# the standard world is unchanged
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("split,seed", sorted(STANDARD_FINGERPRINTS))
def test_standard_datasets_are_unchanged(tmp_path, split, seed):
    generate(tmp_path, split, 8, seed=seed, config=SynthConfig(image_size=64, batch_size=8), progress=False)
    meta_sha, rows = STANDARD_FINGERPRINTS[(split, seed)]
    assert hashlib.sha256((tmp_path / "synth.json").read_bytes()).hexdigest() == meta_sha
    meta = json.loads((tmp_path / "synth.json").read_text())
    assert "poses" not in meta["config"] and "wide" not in meta["config"]
    ds = Dataset(tmp_path)
    for i, (fam, rounds, view, pose_abs, shape_sum, transl, focal, mask_px, vis) in enumerate(rows):
        gt = ds.load_gt(i)
        p = _params(gt)
        assert (p["synth"]["pose_family"], p["synth"]["pose_rounds"]) == (fam, rounds)
        got = [p["synth"]["view_deg"][k] for k in ("yaw", "pitch", "roll")]
        np.testing.assert_allclose(got, view, atol=1e-3)
        np.testing.assert_allclose(np.abs(np.asarray(p["pose"])).sum(), pose_abs, atol=1e-3)
        np.testing.assert_allclose(sum(p["shape"].values()), shape_sum, atol=1e-3)
        np.testing.assert_allclose(np.asarray(p["transl"]).reshape(-1), transl, atol=1e-3)
        np.testing.assert_allclose(gt["K"][0, 0], focal, atol=1e-2)
        assert abs(int((ds.load_mask(i)[0] > 0).sum()) - mask_px) <= 3
        assert "".join(str(int(v)) for v in np.asarray(ds.item(i).keypoints)[:, 2]) == vis


def test_standard_pose_sampler_is_unchanged(model):
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        u = torch.rand(16, NUM_POSE_UNIFORMS, generator=torch.Generator().manual_seed(0))
        pose, fam = PoseSampler(model).from_uniforms(u)
    finally:
        torch.set_num_threads(prev)
    w = torch.rand(pose[0].numel(), generator=torch.Generator().manual_seed(1)).reshape(pose.shape[1:])
    p = pose.double()
    np.testing.assert_allclose(p.abs().flatten(1).sum(1).numpy(), STANDARD_POSE_ABS, atol=1e-3)
    np.testing.assert_allclose((p * w.double()).flatten(1).sum(1).numpy(), STANDARD_POSE_PROJ, atol=1e-3)
    assert fam.tolist() == STANDARD_POSE_FAMILIES


# ----------------------------------------------------------------------------------------------
# the wide pose sampler
# ----------------------------------------------------------------------------------------------


def test_wide_families_all_appear_with_their_weights(wide_sampler):
    n = 3000
    u = torch.rand(n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    counts = torch.bincount(wide_sampler.family_of(u), minlength=len(WIDE_FAMILIES)).double()
    w = torch.tensor(WIDE_FAMILY_WEIGHTS, dtype=torch.float64)
    expect = n * w / w.sum()
    assert (counts > 0).all()
    assert ((counts - expect).abs() < 5 * expect.sqrt()).all()
    # every family's branch is reachable through from_uniforms
    uu = torch.rand(len(WIDE_FAMILIES), NUM_WIDE_POSE_UNIFORMS, generator=torch.Generator().manual_seed(2))
    uu[:, 0] = (w.cumsum(0) - 0.5 * w) / w.sum()
    pose, fam = wide_sampler.from_uniforms(uu)
    assert fam.tolist() == list(range(len(WIDE_FAMILIES))) and torch.isfinite(pose).all()


def _chain_rot(pose: torch.Tensor, joints: list[int]) -> torch.Tensor:
    R = roma.rotvec_to_rotmat(pose[:, joints[0]])
    for j in joints[1:]:
        R = R @ roma.rotvec_to_rotmat(pose[:, j])
    return R


def test_wide_poses_respect_joint_limits(model, wide_sampler):
    """Measured on the posed skeleton (root at identity, Anny frame): knees and elbows at most
    150 degrees, hip flexion / abduction and shoulder elevation inside WIDE_LIMITS."""
    B = 120
    w = torch.tensor(WIDE_FAMILY_WEIGHTS, dtype=torch.float64)
    u = torch.rand(B, NUM_WIDE_POSE_UNIFORMS, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    fam_ids = torch.arange(B) % len(WIDE_FAMILIES)
    u[:, 0] = ((w.cumsum(0) - 0.5 * w) / w.sum())[fam_ids]  # every family, 8 poses each
    pose, fam = wide_sampler.from_uniforms(u)
    assert torch.equal(fam, fam_ids)
    J = wide_sampler.jidx
    chest = _chain_rot(pose, [J[n] for n in ("spine05", "spine04", "spine03", "spine02", "spine01")])
    pose = pose.clone()
    pose[:, 0] = 0.0
    raw, labels = model.raw, list(model.raw.bone_labels)
    with torch.no_grad():
        heads = raw(model.bone_transforms(pose), phenotype_kwargs=model.mean_shape(B))["bone_poses"][
            :, :, :3, 3
        ]

    def direction(a: str, b: str) -> torch.Tensor:
        v = heads[:, labels.index(b)] - heads[:, labels.index(a)]
        return v / v.norm(dim=-1, keepdim=True)

    def angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.rad2deg(torch.acos((a * b).sum(-1).clamp(-1, 1)))

    tol = 1.0
    for s, sign in (("L", 1.0), ("R", -1.0)):
        thigh = direction(f"upperleg01.{s}", f"lowerleg01.{s}")
        shin = direction(f"lowerleg01.{s}", f"foot.{s}")
        upper = direction(f"upperarm01.{s}", f"lowerarm01.{s}")
        fore = direction(f"lowerarm01.{s}", f"wrist.{s}")
        assert angle(thigh, shin).max() <= WIDE_LIMITS["knee"][1] + tol
        assert angle(upper, fore).max() <= WIDE_LIMITS["elbow"][1] + tol
        flex = torch.rad2deg(torch.atan2(-thigh[:, 1], -thigh[:, 2]))
        abd = torch.rad2deg(torch.asin((sign * thigh[:, 0]).clamp(-1, 1)))
        assert (
            flex.min() >= WIDE_LIMITS["hip_flex"][0] - tol and flex.max() <= WIDE_LIMITS["hip_flex"][1] + tol
        )
        assert abd.min() >= WIDE_LIMITS["hip_abd"][0] - tol and abd.max() <= WIDE_LIMITS["hip_abd"][1] + tol
        # the arm's direction in the chest's frame: elevation <= 178, behind the trunk <= 70
        d = (chest.transpose(-1, -2) @ upper[..., None])[..., 0]
        elev = torch.rad2deg(torch.acos((-d[:, 2]).clamp(-1, 1)))
        plane = torch.rad2deg(torch.atan2(-d[:, 1], sign * d[:, 0]))
        assert elev.max() <= WIDE_LIMITS["arm_elev"][1] + tol
        assert elev[plane < -35].max() <= 70 + tol if (plane < -35).any() else True
    # the new families do reach far: deep knees (crouching, kneeling), high hips (kicks)
    knee = angle(direction("upperleg01.L", "lowerleg01.L"), direction("lowerleg01.L", "foot.L"))
    assert knee.max() > 120


def _neutral(B: int) -> dict[str, torch.Tensor]:
    zero = torch.zeros(B)
    keys = ["spine_flex", "spine_lat", "spine_twist", "neck_flex", "neck_lat", "neck_twist", "pelvis_pitch",
            "pelvis_roll"]  # fmt: skip
    side = ["clav_elev", "clav_prot", "arm_twist", "forearm_twist", "wrist_flex", "wrist_dev", "hip_twist",
            "ankle_flex", "ankle_inv", "hip_abd", "hip_flex", "knee", "elbow"]  # fmt: skip
    p = {k: zero.clone() for k in keys}
    for s in "LR":
        p.update({f"{k}_{s}": zero.clone() for k in side})
        p[f"arm_dir_{s}"] = dir_flex_abd(torch.full((B,), 10.0), torch.full((B,), 30.0))
    return p


def test_self_intersection_on_the_new_families(model, wide_sampler):
    """Crossed legs, arms crossing through each other and overlapping hands are rejected by the
    wide sampler (the standard one misses them); a neutral pose is not."""
    B = 4
    p = _neutral(B)
    one = torch.ones(1)
    for s in "LR":
        p[f"hip_abd_{s}"][1] = -25.0  # both legs adducted: they pass through each other
        p[f"arm_dir_{s}"][2] = dir_elev_plane(90 * one, 130 * one)[0]  # straight arms crossing in front
        p[f"elbow_{s}"][2] = 0.0
        p[f"arm_dir_{s}"][3] = dir_elev_plane(80 * one, 105 * one)[0]  # hands overlapping in front
        p[f"elbow_{s}"][3] = 0.0
    pose = wide_sampler._to_pose(p)
    with torch.no_grad():
        v = model(pose, model.mean_shape(B)).vertices
    assert wide_sampler.self_intersecting(v).tolist() == [False, True, True, True]
    assert PoseSampler(model).self_intersecting(v).tolist() == [False, False, False, False]
    hard = wide_sampler.mesh_collisions(v)
    assert hard[0] == 0 and hard[3] > MAX_HARD_FACES  # thin fingers: only the mesh test sees them


def test_sample_poses_keeps_the_family_and_rejects(model, wide_sampler):
    B = 8
    g = torch.Generator().manual_seed(4)
    k = WIDE_FAMILIES.index("arms_crossed")
    w = torch.tensor(WIDE_FAMILY_WEIGHTS, dtype=torch.float64)
    u0 = float((w[:k].sum() + 0.5 * w[k]) / w.sum())

    def draw(idx: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        u = torch.rand(len(idx), *shape, generator=g)
        u[:, 0] = u0 if draw.first else torch.rand(len(idx), generator=g)
        draw.first = False
        return u

    draw.first = True
    view = torch.eye(3).expand(B, 3, 3)
    pose, fam, out, rounds, _ = sample_poses(wide_sampler, model.mean_shape(B), view, draw)
    # later rounds drew other family uniforms, but the first round's family is kept
    assert set(fam.tolist()) <= {k, -1} and (fam == k).sum() >= B // 2
    assert not wide_sampler.self_intersecting(out.vertices[fam == k]).any()


# ----------------------------------------------------------------------------------------------
# the wide world's datasets
# ----------------------------------------------------------------------------------------------


def test_occluder_sampler_geometry():
    cfg = OccluderConfig(count_probs=(0.0, 0.0, 1.0), size_range=(0.2, 0.3), max_cover=1.0)
    u = torch.rand(6, NUM_OCCLUDER_UNIFORMS, generator=torch.Generator().manual_seed(0))
    body = torch.zeros(6, 32, 32, dtype=torch.bool)
    body[:, 8:24, 8:24] = True
    box = torch.tensor([[8.0, 8.0, 16.0, 16.0]]).expand(6, 4)
    cov, rgb, count = sample_occluders(u, body, box, 32, cfg)
    assert count.tolist() == [2] * 6 and cov.any(-1).any(-1).all()
    assert ((rgb >= 0) & (rgb <= 1)).all()
    # each shape's longer half-axis <= 0.3 x 16 px: two shapes cover at most 2 x pi x 4.8^2 pixels
    assert (cov.flatten(1).sum(1) <= 2 * math.pi * 4.8**2 + 40).all()
    cov2, _, count2 = sample_occluders(u, body, box, 32, replace(cfg, max_cover=0.0))
    assert not cov2.any() and (count2 == 0).all()  # dropped: they would hide part of the body


def _rerender_labels(model, gt: dict, size: int) -> np.ndarray:
    v = torch.as_tensor(gt["vertices"], dtype=torch.float64)[None]
    K = torch.as_tensor(gt["K"], dtype=torch.float64)[None]
    pix, depth = project(v, K)
    fi, _, _ = rasterize_front(pix, depth, model.faces, (size, size))
    lab = model.face_parts[fi.clamp_min(0)] + 1
    lab[fi < 0] = 0
    return lab[0].numpy()


def test_truncated_closeups(tmp_path, model):
    """Close-ups cut at the knees or waist: out-of-image keypoints have v = 0, in-image ones
    v > 0, and the mask is the exact geometry's z-buffer cut at the image border."""
    cfg = _wide(framing_probs=(0.0, 0.5, 0.5), occluder_count_probs=(1.0, 0.0, 0.0))
    summary = generate(tmp_path, "standard", 8, seed=5, config=cfg, progress=False)
    assert summary["framing"]["full"] == 0 and summary["occluded_items"] == 0
    ds = Dataset(tmp_path)
    cut = 0
    for i in range(len(ds)):
        gt = ds.load_gt(i)
        assert _params(gt)["synth"]["framing"] in ("knees", "waist")
        kc = gt["keypoints2d_clean"]
        inside = (kc[:, 0] >= 0) & (kc[:, 0] < SIZE) & (kc[:, 1] >= 0) & (kc[:, 1] < SIZE)
        assert (kc[~inside, 2] == 0).all() and (kc[inside, 2] > 0).all()
        kp = np.asarray(ds.item(i).keypoints)
        assert (kp[~inside, 2] == 0).all()
        mask, _ = ds.load_mask(i)
        assert (mask == _rerender_labels(model, gt, SIZE)).mean() > 0.999
        if (~inside).any():
            cut += 1
            border = np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]])
            assert (border > 0).any()  # the body leaves the image: the mask reaches the border
        assert (gt["vertices"][:, 2] >= cfg.wide.min_depth_m - 1e-4).all()
    assert cut >= 6  # close-ups do cut the body


def test_occluders_consistent_between_image_mask_and_keypoints(tmp_path, model):
    """Same seed with and without occluders: same bodies and cameras; covered pixels leave the
    mask and take the occluder's colour; covered visible keypoints become v = 1."""
    a, b = tmp_path / "none", tmp_path / "occ"
    base = dict(framing_probs=(1.0, 0.0, 0.0), occluder_max_cover=0.9)
    generate(
        a, "obese", 8, seed=6, config=_wide(occluder_count_probs=(1.0, 0.0, 0.0), **base), progress=False
    )
    generate(
        b, "obese", 8, seed=6, config=_wide(occluder_count_probs=(0.0, 0.0, 1.0), **base), progress=False
    )
    da, db = Dataset(a), Dataset(b)
    covered_kp = with_occ = 0
    for i in range(len(da)):
        ga, gb = da.load_gt(i), db.load_gt(i)
        np.testing.assert_array_equal(ga["vertices"], gb["vertices"])
        occ = gb["occluder_mask"].astype(bool)
        n_occ = _params(gb)["synth"]["occluders"]
        assert not ga["occluder_mask"].any() and occ.any() == (n_occ == 2) and n_occ in (0, 2)
        with_occ += int(n_occ == 2)
        ma, mb = da.load_mask(i)[0], db.load_mask(i)[0]
        assert (mb[occ] == 0).all() and (mb[~occ] == ma[~occ]).all()
        assert (ma[occ] > 0).sum() <= 0.9 * (ma > 0).sum()  # max_cover
        ia, ib = da.load_image(i), db.load_image(i)
        assert (ia[~occ] == ib[~occ]).all()
        assert not occ.any() or (ia[occ] != ib[occ]).any(-1).mean() > 0.5
        ka, kb = ga["keypoints2d_clean"], gb["keypoints2d_clean"]
        np.testing.assert_array_equal(ka[:, :2], kb[:, :2])
        q = np.floor(ka[:, :2]).astype(int)
        inimg = ka[:, 2] > 0
        hit = np.zeros(17, bool)
        hit[inimg] = occ[q[inimg, 1], q[inimg, 0]]
        expect = np.where(hit & (ka[:, 2] == 2), 1, ka[:, 2])
        np.testing.assert_array_equal(kb[:, 2], expect)
        covered_kp += int((hit & (ka[:, 2] == 2)).sum())
    assert covered_kp > 0 and with_occ >= 5  # a few may be dropped (they would hide > 90 %)


def test_wide_generation_is_deterministic_and_recorded(tmp_path):
    cfg = replace(_wide(), clean=False)
    a, b = tmp_path / "a", tmp_path / "b"
    s = generate(a, "train", 5, seed=9, config=cfg, progress=False)
    generate(b, "train", 3, seed=9, config=cfg, progress=False)
    generate(b, "train", 5, seed=9, config=cfg, progress=False)  # resumes
    assert _tree_hash(a) == _tree_hash(b)
    assert s["poses"] == "wide" and sum(s["framing"].values()) == 5 and set(s["framing"]) == set(FRAMINGS)
    meta = json.loads((a / "synth.json").read_text())
    assert meta["config"]["poses"] == "wide" and meta["config"]["wide"]["pitch_max"] == 45.0
    assert "pitch_max" not in meta["config"]  # replaced by wide.pitch_max
    with pytest.raises(ValueError, match="config"):
        generate(a, "train", 5, seed=9, config=replace(cfg, poses="standard"), progress=False)
    with pytest.raises(ValueError, match="poses"):
        SynthConfig(poses="broad")
    with pytest.raises(ValueError, match="framing_probs"):
        WideConfig(framing_probs=(1.0, 0.0))


def test_benchmark_dataset_dir_names_wide_splits(tmp_path):
    d = dataset_dir("obese", 2, 1, root=tmp_path, poses="wide")
    assert d.name == "obese-wide-n2-s1"
    meta = json.loads((d / "synth.json").read_text())
    assert meta["config"]["poses"] == "wide" and len(Dataset(d)) == 2
    with pytest.raises(ValueError, match="poses"):
        dataset_dir("obese", 2, 1, root=tmp_path, poses="broad")


def test_cli_synth_poses_option(tmp_path):
    out = tmp_path / "d"
    res = CliRunner().invoke(app, ["synth", str(out), "--split", "standard", "--n", "2", "--size", "48",
                                   "--poses", "wide", "--batch", "2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads((out / "synth.json").read_text())["config"]["poses"] == "wide"
    bad = CliRunner().invoke(app, ["synth", str(tmp_path / "e"), "--poses", "broad"])
    assert bad.exit_code != 0
