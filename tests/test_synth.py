"""Synthetic world (everybody.synth: generate, poses, shapes, shading): small, fast, CPU, deterministic."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import everybody as eb
from everybody import render
from everybody.body.surface import vertex_normals
from everybody.camera import project
from everybody.data import Dataset
from everybody.render.front import rasterize_front
from everybody.synth import SynthConfig, generate, item_seed
from everybody.synth.pose_geometry import apply_view, dir_elev_plane, dir_flex_abd, view_rotation
from everybody.synth.poses import FAMILIES, NUM_POSE_UNIFORMS, PoseConfig, PoseSampler
from everybody.synth.shapes import ShapeConfig, ShapeSampler, fast_anthropometry, sample_shapes
from everybody.synth.visibility import KEYPOINT_PARTS

SIZE = 128
WRISTS = {9: 3, 10: 4}  # COCO index -> mask label of its own arm


def _cfg(**kw) -> SynthConfig:
    base = {"image_size": SIZE, "batch_size": 4}
    base.update(kw)
    return SynthConfig(**base)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def model():
    return eb.body.load("anny")


@pytest.fixture(scope="module")
def clean_train(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean_train")
    summary = generate(root, "train", 4, seed=3, config=_cfg(clean=True), progress=False)
    return root, summary


@pytest.fixture(scope="module")
def noisy8(tmp_path_factory):
    """n = 8 from scratch, chunks of 8 (the reference for determinism and resume)."""
    root = tmp_path_factory.mktemp("noisy8")
    generate(root, "standard", 8, seed=1, config=_cfg(image_size=64, batch_size=8), progress=False)
    return root


# ----------------------------------------------------------------------------------------------
# splits and datasets
# ----------------------------------------------------------------------------------------------


def test_train_split_bmi_and_reader(clean_train, model):
    root, summary = clean_train
    assert summary["written"] == 4 and summary["skipped"] == 0
    ds = Dataset(root)
    assert len(ds) == 4 and ds.stems == [f"train_{i:06d}" for i in range(4)]
    assert ds.has_image.all() and ds.has_mask.all() and ds.has_gt.all() and ds.has_K.all()
    shapes = []
    for i in range(4):
        gt = ds.load_gt(i)
        assert gt["body_model"] == model.id and gt["vertices"].shape == (model.num_vertices, 3)
        assert gt["anthropometry"]["bmi"] <= 27.0
        assert gt["keypoints2d_clean"].shape == (17, 3) and gt["keypoints2d_clean"].dtype == np.float32
        assert gt["params"]["synth"]["pose_family"] in (*FAMILIES, "fallback")
        np.testing.assert_allclose(ds.K[i], gt["K"], rtol=1e-6)
        shapes.append([gt["params"]["shape"][k] for k in model.shape_names])
        img = ds.load_image(i)
        mask, kind = ds.load_mask(i)
        assert img.shape == (SIZE, SIZE, 3) and mask.shape == (SIZE, SIZE) and kind == "parts"
        assert set(np.unique(mask)) <= set(range(7)) and (mask > 0).mean() > 0.02
        # bbox = tight box of the mask; adults; the mesh is the model's output with the stored transl
        x, y, w, h = ds.bboxes[i]  # the box, grown like a detector's (>= 1.1x), lies in the image
        assert x + w / 2 - 0.55 * w >= -1 and x + w / 2 + 0.55 * w <= SIZE + 1 and max(w, h) > 0.4 * SIZE
        assert y + h / 2 - 0.55 * h >= -1 and y + h / 2 + 0.55 * h <= SIZE + 1
        ys, xs = np.nonzero(mask)
        np.testing.assert_allclose(
            ds.bboxes[i], [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        )
    shape = torch.tensor(shapes, dtype=torch.float32)
    a = model.anthropometry(shape)
    bmi = np.array([ds.load_gt(i)["anthropometry"]["bmi"] for i in range(4)])
    np.testing.assert_allclose(a["bmi"].numpy(), bmi, rtol=1e-4)
    assert ((shape[:, 1] >= 0.769) & (shape[:, 1] <= 0.84)).all()  # adult Anny ages (18-65 years)
    gt0 = ds.load_gt(0)
    p = gt0["params"]
    with torch.no_grad():
        out = model(torch.tensor([p["pose"]]), shape[:1], torch.tensor([p["transl"]]))
    np.testing.assert_allclose(out.vertices[0].numpy(), gt0["vertices"], atol=1e-5)
    # joints are sums over many vertices: float32 rounding differs between CPUs by up to ~0.1 mm
    np.testing.assert_allclose(out.joints[0].numpy(), gt0["joints3d"], atol=3e-4)


def test_obese_and_pool_splits(tmp_path):
    cfg = _cfg(image_size=64, batch_size=2, images=False)
    obese = generate(tmp_path / "obese", "obese", 2, seed=0, config=cfg, progress=False)
    assert obese["bmi"]["min"] >= 30.0
    ds = Dataset(tmp_path / "obese")
    assert all(ds.load_gt(i)["anthropometry"]["bmi"] >= 30.0 for i in range(2))
    assert not ds.has_image.any() and ds.has_mask.all()
    generate(tmp_path / "pool", "pool", 2, seed=0, config=cfg, progress=False)
    pool = Dataset(tmp_path / "pool")
    assert len(pool) == 2 and not pool.has_gt.any() and pool.has_mask.all()
    assert not (tmp_path / "pool" / "gt").exists()


def test_streams_are_disjoint_between_splits_and_seeds():
    seeds = {
        item_seed(s, split, i)
        for s in (0, 1)
        for split in ("train", "standard", "obese", "pool")
        for i in range(50)
    }
    assert len(seeds) == 2 * 4 * 50


# ----------------------------------------------------------------------------------------------
# visibility, masks and keypoints
# ----------------------------------------------------------------------------------------------


def test_visibility_agrees_with_depth_buffer(clean_train, model):
    """v = 2: nothing in front of the keypoint beyond its local tolerance in the exact z-buffer;
    v = 1: the exact z-buffer has a surface in front of it; v = 0: outside the image."""
    root, _ = clean_train
    ds = Dataset(root)
    gts = [ds.load_gt(i) for i in range(len(ds))]
    V = torch.from_numpy(np.stack([g["vertices"] for g in gts]))
    J = torch.from_numpy(np.stack([g["joints3d"] for g in gts]))
    K = torch.from_numpy(np.stack([g["K"] for g in gts]))
    vpix, vd = project(V, K)
    _, _, zbuf = render.rasterize(vpix, vd, model.faces, (SIZE, SIZE))
    jpix, _ = project(J, K)
    radius = torch.cdist(J, V).amin(-1)
    n = {0: 0, 1: 0, 2: 0}
    for b, g in enumerate(gts):
        kc = g["keypoints2d_clean"]
        np.testing.assert_allclose(kc[:, :2], jpix[b].numpy(), atol=1e-3)
        np.testing.assert_array_equal(kc[:, 2], ds.keypoints[b][:, 2])  # clean annotations
        for k in range(17):
            v = int(kc[k, 2])
            n[v] += 1
            x, y = kc[k, :2]
            if v == 0:
                assert not (0 <= x < SIZE and 0 <= y < SIZE)
                continue
            zk = float(J[b, k, 2])
            zb = float(zbuf[b, int(y), int(x)])
            if v == 1:
                assert zb < zk - 5e-3, (b, k)
            else:
                tol = max(0.05, 2.5 * float(radius[b, k]))
                assert zb >= zk - tol - 1e-3, (b, k, zb, zk, tol)
    assert n[1] > 0 and n[2] > 0


def test_visible_wrists_fall_on_their_arm(clean_train):
    root, _ = clean_train
    ds = Dataset(root)
    count = 0
    for i in range(len(ds)):
        mask, _ = ds.load_mask(i)
        kp = ds.keypoints[i]
        for k, label in WRISTS.items():
            if kp[k, 2] == 2:
                col, row = int(kp[k, 0]), int(kp[k, 1])
                assert (mask[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2] == label).any(), (i, k)
                count += 1
        # every visible keypoint lies on (or next to) the silhouette
        for x, y, v in kp:
            if v == 2:
                assert (mask[max(int(y) - 1, 0) : int(y) + 2, max(int(x) - 1, 0) : int(x) + 2] > 0).any()
    assert count >= 2


def test_keypoint_parts_cover_coco17():
    assert len(KEYPOINT_PARTS) == 17 and KEYPOINT_PARTS[9] == (2,) and KEYPOINT_PARTS[12] == (1, 5)


def test_noise_is_mild_and_local(tmp_path, clean_train):
    """Same seed with and without noise: identical bodies; masks differ only at part boundaries,
    keypoints by about kp_jitter x box size, a few dropped."""
    root_clean, _ = clean_train
    root = tmp_path / "noisy"
    generate(root, "train", 4, seed=3, config=_cfg(images=False), progress=False)
    clean, noisy = Dataset(root_clean), Dataset(root)
    np.testing.assert_array_equal(clean.load_gt(0)["vertices"], noisy.load_gt(0)["vertices"])
    for i in range(4):
        mc, _ = clean.load_mask(i)
        mn, _ = noisy.load_mask(i)
        changed = mc != mn
        assert changed.any() and changed.mean() < 0.05
        # a changed pixel is within 1 px of a different clean label
        lab = torch.from_numpy(mc.astype(np.float32))[None, None]
        mx = torch.nn.functional.max_pool2d(lab, 3, 1, 1)[0, 0].numpy()
        mn_ = -torch.nn.functional.max_pool2d(-lab, 3, 1, 1)[0, 0].numpy()
        assert (mx[changed] != mn_[changed]).all()
        kc, kn = clean.keypoints[i], noisy.keypoints[i]
        both = (kc[:, 2] > 0) & (kn[:, 2] > 0)
        side = clean.bboxes[i][2:].max()
        d = np.linalg.norm(kc[both, :2] - kn[both, :2], axis=1)
        assert d.max() < 5 * 0.01 * side + 1e-3 and d.mean() > 0
        assert np.array_equal(kn[both, 2], kc[both, 2])


# ----------------------------------------------------------------------------------------------
# determinism and resume
# ----------------------------------------------------------------------------------------------


def test_deterministic_bytes(tmp_path, noisy8):
    generate(tmp_path / "b", "standard", 8, seed=1, config=_cfg(image_size=64, batch_size=8), progress=False)
    a, b = _files(noisy8), _files(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) == 1 + 1 + 3 * 8  # annotations, synth.json, 3 files / item
    for k in a:
        assert a[k] == b[k], k


def test_resume_partial_chunk_equals_scratch(tmp_path, noisy8):
    root = tmp_path / "resume"
    first = generate(root, "standard", 4, seed=1, config=_cfg(image_size=64, batch_size=8), progress=False)
    assert first["written"] == 4
    second = generate(root, "standard", 8, seed=1, config=_cfg(image_size=64, batch_size=8), progress=False)
    assert second["written"] == 4 and second["skipped"] == 4
    assert _files(root) == _files(noisy8)
    again = generate(root, "standard", 8, seed=1, config=_cfg(image_size=64, batch_size=8), progress=False)
    assert again["written"] == 0 and again["skipped"] == 8


def test_resume_across_chunks_and_settings_check(tmp_path):
    cfg = _cfg(image_size=64, images=False, batch_size=2)
    generate(tmp_path / "a", "pool", 4, seed=2, config=cfg, progress=False)
    generate(tmp_path / "b", "pool", 2, seed=2, config=cfg, progress=False)
    (tmp_path / "b" / "masks" / "pool_000001.png").unlink()  # a crash after annotations were flushed is
    generate(tmp_path / "b", "pool", 4, seed=2, config=cfg, progress=False)  # not repaired, but chunks go on
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert set(a) - set(b) == {"masks/pool_000001.png"}
    assert all(a[k] == b[k] for k in b)
    with pytest.raises(ValueError, match="seed"):
        generate(tmp_path / "a", "pool", 4, seed=5, config=cfg, progress=False)
    with pytest.raises(ValueError, match="config"):
        generate(
            tmp_path / "a",
            "pool",
            4,
            seed=2,
            config=_cfg(image_size=64, images=False, batch_size=2, kp_drop=0.1),
            progress=False,
        )


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="split"):
        generate(tmp_path, "test", 2, config=_cfg())
    with pytest.raises(ValueError, match="n"):
        generate(tmp_path, "train", -1, config=_cfg())
    with pytest.raises(ValueError, match="kp_drop"):
        SynthConfig(kp_drop=1.5)
    with pytest.raises(ValueError, match="mask_noise"):
        SynthConfig(mask_noise=-1)
    with pytest.raises(ValueError, match="family_weights"):
        SynthConfig(family_weights=(1.0, 0.0))
    with pytest.raises(ValueError, match="age_years"):
        SynthConfig(age_years=(10.0, 30.0))


# ----------------------------------------------------------------------------------------------
# rasteriser, poses, shapes
# ----------------------------------------------------------------------------------------------


def test_fast_rasterizer_matches_exact(clean_train, model):
    root, _ = clean_train
    ds = Dataset(root)
    gts = [ds.load_gt(i) for i in range(2)]
    V = torch.from_numpy(np.stack([g["vertices"] for g in gts]))
    K = torch.from_numpy(np.stack([g["K"] for g in gts]))
    pix, d = project(V, K)
    f1, b1, z1 = rasterize_front(pix, d, model.faces, (SIZE, SIZE))
    f2, b2, z2 = render.rasterize(pix, d, model.faces, (SIZE, SIZE))
    assert (f1 == f2).float().mean() > 0.999
    same = (f1 == f2) & (f1 >= 0)
    torch.testing.assert_close(z1[same], z2[same], atol=1e-4, rtol=0)
    torch.testing.assert_close(b1[same], b2[same], atol=1e-4, rtol=0)
    labels = model.face_parts[f1.clamp_min(0)] + 1
    labels[f1 < 0] = 0
    mask = np.stack([ds.load_mask(i)[0] for i in range(2)])
    assert (labels.numpy() == mask).mean() > 0.999  # clean masks are the z-buffer labels


def _neutral_params(B: int) -> dict[str, torch.Tensor]:
    """Anatomical angles of PoseSampler._to_pose, all zero (arms hanging, legs straight)."""
    zero = torch.zeros(B)
    keys = [
        "spine_flex",
        "spine_lat",
        "spine_twist",
        "neck_flex",
        "neck_lat",
        "neck_twist",
        "pelvis_pitch",
        "pelvis_roll",
    ]
    side = ["clav_elev", "clav_prot", "arm_twist", "forearm_twist", "wrist_flex", "wrist_dev", "hip_twist",
            "ankle_flex", "ankle_inv", "hip_abd", "hip_flex", "knee", "elbow"]  # fmt: skip
    p = {k: zero.clone() for k in keys}
    for s in "LR":
        p.update({f"{k}_{s}": zero.clone() for k in side})
        p[f"arm_dir_{s}"] = dir_elev_plane(torch.full((B,), 10.0), zero)
    return p


def test_pose_sampler_reaches_targets_and_is_symmetric(model):
    ps = PoseSampler(model)
    B = 3
    u = torch.rand(B, NUM_POSE_UNIFORMS, generator=torch.Generator().manual_seed(0))
    pose, fam = ps.from_uniforms(u)
    assert pose.shape == (B, 22, 3) and torch.isfinite(pose).all() and (fam >= 0).all()
    safe, fam_safe = ps.from_uniforms(u, safe=True)  # the fallback of sample_poses
    assert torch.isfinite(safe).all() and (fam_safe == -1).all()
    with torch.no_grad():
        assert not ps.self_intersecting(model(safe, model.mean_shape(B)).vertices).any()
    p = _neutral_params(B)
    for s in "LR":
        p[f"elbow_{s}"] = torch.tensor([10.0, 90.0, 120.0])
        p[f"knee_{s}"] = torch.tensor([0.0, 90.0, 45.0])
        p[f"hip_flex_{s}"] = torch.tensor([0.0, 90.0, -20.0])
        p[f"arm_dir_{s}"] = dir_elev_plane(
            torch.tensor([20.0, 90.0, 160.0]), torch.tensor([0.0, 90.0, 30.0])
        )
    pose = ps._to_pose(p)
    pose[:, 0] = 0.0  # Anny frame
    raw, labels = model.raw, list(model.raw.bone_labels)
    with torch.no_grad():
        heads = raw(model.bone_transforms(pose), phenotype_kwargs=model.mean_shape(B))["bone_poses"][
            :, :, :3, 3
        ]

    def direction(a: str, b: str) -> torch.Tensor:
        v = heads[:, labels.index(b)] - heads[:, labels.index(a)]
        return v / v.norm(dim=-1, keepdim=True)

    torch.testing.assert_close(direction("upperarm01.L", "lowerarm01.L"), p["arm_dir_L"], atol=1e-4, rtol=0)
    du, df = direction("upperarm01.L", "lowerarm01.L"), direction("lowerarm01.L", "wrist.L")
    torch.testing.assert_close(torch.rad2deg(torch.acos((du * df).sum(-1))), p["elbow_L"], atol=0.05, rtol=0)
    thigh = direction("upperleg01.L", "lowerleg01.L")
    torch.testing.assert_close(thigh[:, 1], -torch.sin(torch.deg2rad(p["hip_flex_L"])), atol=1e-4, rtol=0)
    mirror = torch.tensor([-1.0, 1.0, 1.0])
    for bone in ("wrist", "lowerarm01", "foot"):
        torch.testing.assert_close(
            heads[:, labels.index(bone + ".L")],
            heads[:, labels.index(bone + ".R")] * mirror,
            atol=1e-5,
            rtol=0,
        )


def test_view_and_upright_convention(model):
    ps = PoseSampler(model)
    pose, _ = ps.from_uniforms(torch.full((1, NUM_POSE_UNIFORMS), 0.5))
    with torch.no_grad():
        j0 = model(pose, model.mean_shape(1)).joints[0]
        R = view_rotation(torch.tensor([math.pi / 2]), torch.zeros(1), torch.zeros(1))
        j1 = model(apply_view(pose, R), model.mean_shape(1)).joints[0]
    assert j0[0, 1] < j0[15, 1] - 1.0  # upright in the OpenCV camera: nose above (smaller y) the ankle
    assert j0[0, 2] < j0[[11, 12], 2].mean()  # facing the camera: nose nearer than the hips
    assert j0[5, 0] > j0[6, 0]  # the subject's left shoulder on the image right
    torch.testing.assert_close(j1[:, 1], j0[:, 1], atol=1e-5, rtol=0)  # yaw keeps heights


def test_self_intersection_flags_hand_in_torso(model):
    ps = PoseSampler(model, PoseConfig())
    p = _neutral_params(2)
    p["arm_dir_L"] = dir_flex_abd(torch.full((2,), 10.0), torch.full((2,), 5.0))
    p["arm_twist_L"] = torch.tensor([50.0, 50.0])  # internal rotation: the forearm swings medially
    p["elbow_L"] = torch.tensor([10.0, 150.0])  # almost straight / folded into the belly
    pose = ps._to_pose(p)
    with torch.no_grad():
        out = model(pose, model.mean_shape(2))
    assert ps.self_intersecting(out.vertices).tolist() == [False, True]


def test_shapes_distribution_and_fast_anthropometry(model):
    sampler = ShapeSampler(model, ShapeConfig())
    u = torch.rand(6, 6, generator=torch.Generator().manual_seed(1))
    s1, s2 = sampler.propose(u), sampler.propose(u.clone())
    assert torch.equal(s1, s2) and ((s1 >= 0) & (s1 <= 1)).all()
    a, b = fast_anthropometry(model, s1), model.anthropometry(s1)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    g = torch.Generator().manual_seed(0)

    def draw(idx, shape):
        return torch.rand(len(idx), *shape, generator=g)

    shape, anthro = sample_shapes(sampler, draw, 4, (31.0, 100.0))
    assert (anthro["bmi"] >= 31).all()
    with pytest.raises(RuntimeError, match="bmi_range"):
        sample_shapes(ShapeSampler(model, ShapeConfig(max_rounds=2)), draw, 2, (80.0, 90.0))


def test_vertex_normals_point_outward(model):
    with torch.no_grad():
        v = model(model.zero_pose(1), model.mean_shape(1)).vertices
    n = vertex_normals(v, model.faces)
    torso = model.vertex_parts == 1
    c = v[0, torso].mean(0)
    assert ((n[0, torso] * (v[0, torso] - c)).sum(-1) > 0).float().mean() > 0.9


def test_annotations_json_is_coco(clean_train):
    root, _ = clean_train
    ann = json.loads((root / "annotations.json").read_text())
    assert [im["file_name"] for im in ann["images"]] == [f"train_{i:06d}.png" for i in range(4)]
    assert all(len(a["keypoints"]) == 51 and a["category_id"] == 1 for a in ann["annotations"])
    assert ann["images"][0]["camera"]["K"][2] == [0, 0, 1]
    meta = json.loads((root / "synth.json").read_text())
    assert meta["split"] == "train" and meta["config"]["image_size"] == SIZE
