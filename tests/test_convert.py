"""`everybody convert`: each dataset's layout in miniature (real keys, dtypes and shapes, tiny
images), converted through the CLI and the library, read back with ``everybody.data.Dataset``."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from PIL import Image
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from everybody.body import keypoints as kp
from everybody.body.smpl import SMPL_PARENTS, load_smpl
from everybody.cli import app
from everybody.convert import REPORT_FILE, ConvertConfig, ConvertError, convert
from everybody.data import Dataset, read_gt

RUNNER = CliRunner()
COCO = {n: i for i, n in enumerate(kp.COCO17_NAMES)}


def _cli(*args: str):
    return RUNNER.invoke(app, ["convert", *map(str, args)])


def _image(path: Path, w: int, h: int, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


# ---------------------------------------------------------------------------------------------- SMPL


def _smpl_dict(seed: int, scale: float) -> dict[str, np.ndarray]:
    """SMPL-format arrays: 6890 vertices in 24 clusters (one per joint), one-hot skinning weights."""
    rng = np.random.default_rng(seed)
    n = 6890
    block = np.arange(n) % 24
    joints = rng.normal(scale=0.3, size=(24, 3)) * scale
    v = joints[block] + rng.normal(scale=0.03, size=(n, 3))
    j_reg = np.zeros((24, n))
    j_reg[block, np.arange(n)] = 1.0
    j_reg /= j_reg.sum(1, keepdims=True)
    weights = np.zeros((n, 24))
    weights[np.arange(n), block] = 1.0
    parents = np.array(SMPL_PARENTS)
    return {
        "v_template": v,
        "shapedirs": rng.normal(scale=0.01, size=(n, 3, 10)),
        "posedirs": rng.normal(scale=1e-3, size=(n, 3, 207)).astype(np.float32),
        "J_regressor": j_reg,
        "weights": weights,
        "kintree_table": np.stack([np.where(parents < 0, 4294967295, parents), np.arange(24)]).astype(
            np.int64
        ),
        "f": rng.integers(0, n, size=(200, 3)).astype(np.int64),
    }


@pytest.fixture(scope="module")
def smpl_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("smpl")
    np.savez(d / "SMPL_MALE.npz", **_smpl_dict(1, 1.0))
    np.savez(d / "SMPL_FEMALE.npz", **_smpl_dict(2, 0.9))
    return d


# ---------------------------------------------------------------------------------------------- maps


def test_joint_maps_match_spin_and_openpose():
    # SPIN's coco.py puts COCO joint k at global index joints_idx[k]
    assert kp.mapping("spin24", "coco").tolist() == [19, 20, 21, 22, 23, 9, 8, 10, 7, 11, 6, 3, 2, 4, 1, 5, 0]
    # OpenPose-18: Nose, Neck, RSho, REl, RWr, LSho, LEl, LWr, RHip, RKnee, RAnk, LHip, LKnee, LAnk, REye, LEye, REar, LEar
    assert kp.mapping("openpose18", "coco").tolist() == [
        0,
        15,
        14,
        17,
        16,
        5,
        2,
        6,
        3,
        7,
        4,
        11,
        8,
        12,
        9,
        13,
        10,
    ]
    assert kp.flip_indices("spin24")[:6] == (5, 4, 3, 2, 1, 0)


# ---------------------------------------------------------------------------------------------- SSP-3D


def _ssp3d(root: Path, n: int = 3, drop: str | None = None, betas_scale: tuple[float, ...] = (0.0, 3.0, 3.0)):
    rng = np.random.default_rng(0)
    fnames = np.array([f"ssp_{i:04d}.png" for i in range(n)])
    j2d = np.concatenate([rng.uniform(2, 30, (n, 17, 2)), rng.uniform(0.0, 1.0, (n, 17, 1))], -1)
    j2d[0, 3, 2] = 0.0  # an undetected joint
    shapes = np.stack([np.full(10, s) for s in betas_scale[:n]]).astype(np.float32)
    poses = rng.normal(scale=0.2, size=(n, 72)).astype(np.float32)
    poses[:, 0] = np.pi  # upright in the camera frame
    labels = {
        "fnames": fnames,
        "shapes": shapes,
        "poses": poses,
        "joints2D": j2d.astype(np.float32),
        "cam_trans": np.tile(np.array([0.0, 0.2, 40.0], np.float32), (n, 1)),
        "genders": np.array(["m", "f", "m"][:n]),
        "bbox_centres": np.full((n, 2), 16.0, np.float32),
        "bbox_whs": np.full((n,), 28.0, np.float32),
    }
    if drop:
        labels.pop(drop)
    root.mkdir(parents=True, exist_ok=True)
    np.savez(root / "labels.npz", **labels)
    for i, f in enumerate(fnames):
        if i != 2:  # item 2 has no image
            _image(root / "images" / f, 32, 32, i)
        if i != 1:  # item 1 has no silhouette
            sil = np.zeros((32, 32), np.uint8)
            sil[4:28, 10:20] = 1
            (root / "silhouettes").mkdir(exist_ok=True)
            Image.fromarray(sil).save(root / "silhouettes" / f)
    return labels


def test_ssp3d_cli_reads_back(tmp_path):
    labels = _ssp3d(tmp_path / "ssp")
    out = tmp_path / "ds"
    res = _cli("ssp3d", tmp_path / "ssp", "--out", out)
    assert res.exit_code == 0, res.output
    ds = Dataset(out)
    assert ds.stems == ["ssp_0000", "ssp_0001"]
    rep = json.loads((out / REPORT_FILE).read_text())
    assert rep["skipped"][0]["item"] == "ssp_0002" and "not found" in rep["skipped"][0]["reason"]
    assert any("ssp_0001" in w and "mask" in w for w in rep["warnings"])
    it = ds.item(0)
    np.testing.assert_allclose(it.keypoints[:, :2][it.keypoints[:, 2] > 0], labels["joints2D"][0, :, :2][
        labels["joints2D"][0, :, 2] > 0], atol=1e-3)  # fmt: skip
    assert it.keypoints[3, 2] == 0 and (it.keypoints[np.arange(17) != 3, 2] == 2).all()
    np.testing.assert_allclose(it.K, [[5000, 0, 16], [0, 5000, 16], [0, 0, 1]])
    mask, kind = ds.load_mask(0)
    assert kind == "silhouette" and mask[10, 15] == 255 and mask[0, 0] == 0
    assert not ds.has_mask[1] and not ds.has_gt.any()
    smpl = ds.extras(0)["annotation"]["smpl"]
    assert smpl["gender"] == "male" and smpl["frame"] == "camera"
    np.testing.assert_allclose(smpl["pose"], labels["poses"][0], atol=1e-5)
    assert (ds.load_image(0) == np.asarray(Image.open(tmp_path / "ssp/images/ssp_0000.png"))).all()


def test_ssp3d_subset_without_smpl_is_skipped_with_a_message(tmp_path):
    _ssp3d(tmp_path / "ssp")
    res = _cli("ssp3d", tmp_path / "ssp", "--out", tmp_path / "ds", "--pvet-subset")
    assert res.exit_code == 0
    assert "subset rule" in res.output and "needs an SMPL model" in res.output
    assert len(Dataset(tmp_path / "ds")) == 2


def test_ssp3d_gt_and_subset_with_smpl(tmp_path, smpl_dir):
    labels = _ssp3d(tmp_path / "ssp", betas_scale=(3.0, 0.0, 3.0))
    _image(tmp_path / "ssp/images/ssp_0002.png", 32, 32, 2)
    cfg = ConvertConfig(smpl_path=smpl_dir, pvet_subset=True)
    report = convert("ssp3d", tmp_path / "ssp", tmp_path / "ds", cfg)
    assert report.gt == "smpl"
    assert [s["item"] for s in report.skipped] == ["ssp_0001"] and "PVE-T" in report.skipped[0]["reason"]
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["ssp_0000", "ssp_0002"] and ds.has_gt.all()
    g = read_gt(ds.gt_path(0))
    assert g["body_model"] == "smpl/male" and g["params"]["frame"] == "camera"
    male = load_smpl(smpl_dir, "male")
    with torch.no_grad():
        ref = male(torch.tensor(labels["poses"][:1]).view(1, 24, 3), torch.tensor(labels["shapes"][:1]),
                   torch.tensor(labels["cam_trans"][:1]))  # fmt: skip
    np.testing.assert_allclose(g["vertices"], ref.vertices[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(g["rest_vertices"], ref.rest_vertices[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(g["K"], ds.K[0])
    assert ds.extras(0)["annotation"]["pvet_mean_shape_mm"] >= 22.5


@pytest.mark.parametrize("key", ["cam_trans", "joints2D"])
def test_ssp3d_missing_key_names_file_and_key(tmp_path, key):
    _ssp3d(tmp_path / "ssp", drop=key)
    res = _cli("ssp3d", tmp_path / "ssp", "--out", tmp_path / "ds")
    assert res.exit_code == 2
    line = res.output.strip().splitlines()[-1]
    assert line == f"error: {tmp_path / 'ssp' / 'labels.npz'}: {key}: missing key"


def test_ssp3d_wrong_shape_names_key(tmp_path):
    _ssp3d(tmp_path / "ssp")
    z = dict(np.load(tmp_path / "ssp/labels.npz"))
    z["poses"] = z["poses"][:, :69]
    np.savez(tmp_path / "ssp/labels.npz", **z)
    with pytest.raises(ConvertError, match=r"labels\.npz: poses: expected shape \(3, 72\), got \(3, 69\)"):
        convert("ssp3d", tmp_path / "ssp", tmp_path / "ds")


def test_resume_and_limit(tmp_path):
    _ssp3d(tmp_path / "ssp")
    r1 = convert("ssp3d", tmp_path / "ssp", tmp_path / "ds", ConvertConfig(limit=1))
    assert r1.written == 1 and len(Dataset(tmp_path / "ds")) == 1
    r2 = convert("ssp3d", tmp_path / "ssp", tmp_path / "ds", ConvertConfig(link="hardlink"))
    assert (r2.kept, r2.written) == (1, 1)
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["ssp_0000", "ssp_0001"] and ds.has_image.all()
    assert os.stat(ds.image_path(1)).st_ino == os.stat(tmp_path / "ssp/images/ssp_0001.png").st_ino


# ---------------------------------------------------------------------------------------------- 3DPW


def _pw3d(root: Path, frames: int = 3, people: int = 2, sequence: object = "downtown_test_00") -> dict:
    rng = np.random.default_rng(1)
    cam_poses = np.tile(np.eye(4), (frames, 1, 1))
    for f in range(frames):
        cam_poses[f, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
        cam_poses[f, :3, 3] = [0.1 * f, 0.5, 4.0]
    poses2d = []
    for _p in range(people):
        a = np.concatenate([rng.uniform(5, 60, (frames, 2, 18)), rng.uniform(0.1, 1, (frames, 1, 18))], 1)
        a[:, 2, 1] = 0.0  # an undetected neck
        poses2d.append(a)
    data = {
        "sequence": sequence,
        "genders": ["m", "f"][:people],
        "poses": [rng.normal(scale=0.3, size=(frames, 72)) for _ in range(people)],
        "betas": [rng.normal(size=300) for _ in range(people)],
        "trans": [rng.normal(size=(frames, 3)) for _ in range(people)],
        "cam_poses": cam_poses,
        "cam_intrinsics": np.array([[1961.0, 0, 540.0], [0, 1969.0, 960.0], [0, 0, 1]]),
        "poses2d": poses2d,
        "campose_valid": [np.array([1, 1, 0][:frames]), np.ones(frames)][:people],
        "jointPositions": [rng.normal(size=(frames, 72)) for _ in range(people)],
        "img_frame_ids": np.arange(frames),
    }
    d = root / "sequenceFiles" / "test"
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "downtown_test_00.pkl", "wb") as fh:
        pickle.dump(data, fh, protocol=2)
    for f in range(frames):
        _image(root / "imageFiles" / "downtown_test_00" / f"image_{f:05d}.jpg", 64, 48, f)
    return data


def test_3dpw_cli_keypoints_and_K(tmp_path):
    data = _pw3d(tmp_path / "pw")
    res = _cli("3dpw", tmp_path / "pw", "--out", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["downtown_test_00_00000_p0", "downtown_test_00_00001_p0", "downtown_test_00_00000_p1",
                        "downtown_test_00_00001_p1", "downtown_test_00_00002_p1"]  # fmt: skip
    rep = json.loads((tmp_path / "ds" / REPORT_FILE).read_text())
    assert rep["skipped"] == [{"item": "downtown_test_00_00002_p0", "reason": "campose_valid is 0"}]
    np.testing.assert_allclose(ds.K[0], data["cam_intrinsics"])
    it = ds.item(ds.index("downtown_test_00_00001_p1"))
    src = data["poses2d"][1][1].T  # (18, 3)
    for op, name in (
        (0, "nose"),
        (2, "right_shoulder"),
        (5, "left_shoulder"),
        (10, "right_ankle"),
        (17, "left_ear"),
    ):
        np.testing.assert_allclose(it.keypoints[COCO[name], :2], src[op, :2], atol=1e-3)
        assert it.keypoints[COCO[name], 2] == 2
    ex = ds.extras(ds.index("downtown_test_00_00001_p1"))
    assert ex["annotation"]["smpl"]["frame"] == "world" and ex["annotation"]["smpl"]["gender"] == "female"
    assert len(ex["annotation"]["smpl"]["betas"]) == 10 and ex["image"]["frame"] == 1


def test_3dpw_gt_is_the_world_mesh_in_camera_frame(tmp_path, smpl_dir):
    data = _pw3d(tmp_path / "pw", frames=2, people=1)
    convert("3dpw", tmp_path / "pw", tmp_path / "ds", ConvertConfig(smpl_path=smpl_dir))
    ds = Dataset(tmp_path / "ds")
    assert ds.has_gt.all() and len(ds) == 2
    male = load_smpl(smpl_dir, "male").double()
    for f in range(2):
        g = read_gt(ds.gt_path(f))
        with torch.no_grad():
            world = male(torch.tensor(data["poses"][0][f:f + 1]).view(1, 24, 3),
                         torch.tensor(data["betas"][0][None, :10]), torch.tensor(data["trans"][0][f:f + 1]))  # fmt: skip
        cam = world.vertices[0].numpy() @ data["cam_poses"][f, :3, :3].T + data["cam_poses"][f, :3, 3]
        np.testing.assert_allclose(g["vertices"], cam, atol=2e-4)
        assert g["body_model"] == "smpl/male"


def test_3dpw_pickle_runs_no_code_and_names_bad_key(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    _pw3d(tmp_path / "pw", sequence=Evil())
    with pytest.raises(ConvertError, match=r"downtown_test_00\.pkl: sequence: expected a string"):
        convert("3dpw", tmp_path / "pw", tmp_path / "ds")
    assert not marker.exists()


def test_3dpw_missing_key(tmp_path):
    _pw3d(tmp_path / "pw")
    p = tmp_path / "pw/sequenceFiles/test/downtown_test_00.pkl"
    with open(p, "rb") as fh:
        d = pickle.load(fh)
    del d["cam_poses"]
    with open(p, "wb") as fh:
        pickle.dump(d, fh, protocol=2)
    res = _cli("3dpw", tmp_path / "pw", "--out", tmp_path / "ds")
    assert res.exit_code == 2 and res.output.strip().endswith(f"{p}: cam_poses: missing key")


# ---------------------------------------------------------------------------------------------- SPIN npz


def _spin_npz(path: Path, names: list[str], with_part: bool = True, with_smpl: bool = True) -> dict:
    rng = np.random.default_rng(2)
    n = len(names)
    part = np.zeros((n, 24, 3))
    part[:, :, :2] = rng.uniform(5, 40, (n, 24, 2))
    part[:, :14, 2] = 1  # LSP-style 14 + the rest unlabelled
    S = np.zeros((n, 24, 4))
    S[:, :, :3] = rng.normal(scale=0.3, size=(n, 24, 3))
    S[:, :19, 3] = 1  # H36M gives no eyes / ears / nose
    arrs = {"imgname": np.array(names), "center": np.full((n, 2), 24.0), "scale": np.full((n,), 0.18)}
    if with_part:
        arrs["part"] = part
    if with_smpl:
        arrs |= {"S": S, "pose": rng.normal(size=(n, 72)), "shape": rng.normal(size=(n, 10))}
    np.savez(path, **arrs)
    return arrs


def test_h36m_spin_npz(tmp_path):
    root = tmp_path / "h36m"
    names = ["images/S9_Directions_1.54138969_000001.jpg", "images/S9_Directions_1.54138969_000006.jpg"]
    for i, n in enumerate(names):
        _image(root / n, 48, 48, i)
    arrs = _spin_npz(root / "h36m_valid_protocol2.npz", names)
    res = _cli("h36m", root, "--out", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["S9_Directions_1.54138969_000001", "S9_Directions_1.54138969_000006"]
    it = ds.item(0)
    np.testing.assert_allclose(it.keypoints[COCO["left_shoulder"], :2], arrs["part"][0, 9, :2], atol=1e-3)
    np.testing.assert_allclose(it.keypoints[COCO["right_ankle"], :2], arrs["part"][0, 0, :2], atol=1e-3)
    assert it.keypoints[COCO["nose"], 2] == 0 and (it.keypoints[5:, 2] == 2).all()
    side = 200 * 0.18 / 0.9
    np.testing.assert_allclose(it.bbox, [24 - side / 2, 24 - side / 2, side, side], atol=1e-3)
    k3 = np.array(ds.extras(0)["annotation"]["keypoints3d"])
    np.testing.assert_allclose(k3[COCO["left_hip"], :3], arrs["S"][0, 3, :3], atol=1e-5)
    assert k3[COCO["nose"], 3] == 0 and k3[COCO["left_hip"], 3] == 1
    np.testing.assert_allclose(ds.extras(0)["annotation"]["keypoints3d_spin24"], arrs["S"][0], atol=1e-5)
    assert ds.extras(0)["annotation"]["smpl"]["frame"] == "as_stored" and not ds.has_gt.any()


def test_h36m_without_part_warns(tmp_path):
    root = tmp_path / "h36m"
    _image(root / "images/a.jpg", 48, 48)
    _spin_npz(root / "p1.npz", ["images/a.jpg"], with_part=False)
    report = convert("h36m", root, tmp_path / "ds")
    assert any("no 'part' key" in w for w in report.warnings)
    assert (Dataset(tmp_path / "ds").keypoints[0, :, 2] == 0).all()


def test_mpii_spin_npz_people_of_one_image(tmp_path):
    root = tmp_path / "mpii"
    _image(root / "images/015601864.jpg", 48, 40)
    _spin_npz(root / "mpii_train.npz", ["images/015601864.jpg"] * 2 + ["images/missing.jpg"], with_smpl=False)
    report = convert("mpii", root, tmp_path / "ds")
    assert Dataset(tmp_path / "ds").stems == ["015601864", "015601864_p1"]
    assert report.skipped[0]["item"] == "missing"
    with pytest.raises(ConvertError, match=r"official MPII \.mat annotations are not supported"):
        convert(
            "mpii", root, tmp_path / "ds2", ConvertConfig(annotations=root / "mpii_human_pose_v1_u12_1.mat")
        )
    np.savez(root / "bad.npz", imgname=np.array(["images/015601864.jpg"]), center=np.zeros((1, 2)))
    with pytest.raises(ConvertError, match=r"bad\.npz: scale: missing key"):
        convert("mpii", root, tmp_path / "ds3", ConvertConfig(annotations=root / "bad.npz"))


# ---------------------------------------------------------------------------------------------- LSP


def test_lsp_joints_and_part_segmentation(tmp_path):
    root = tmp_path / "lsp"
    rng = np.random.default_rng(3)
    joints = np.zeros((3, 14, 2))
    joints[:2] = rng.uniform(2, 30, (2, 14, 2))
    joints[2, 4, 0] = 1  # left knee of image 1 occluded
    scipy.io.savemat(root.mkdir(parents=True) or root / "joints.mat", {"joints": joints})
    for i in range(2):
        _image(root / "images" / f"im{i + 1:04d}.jpg", 32, 24, i)
    seg = tmp_path / "upi-s1h" / "data" / "lsp"
    seg.mkdir(parents=True)
    parts = np.zeros((24, 32), np.uint8)
    parts[2:6, 10:14], parts[6:14, 10:14], parts[14:22, 8:12], parts[0, 0] = 1, 2, 5, 255
    Image.fromarray(parts).save(seg / "im0001_part_segmentation.png")
    Image.fromarray(((parts > 0) * 255).astype(np.uint8)).save(seg / "im0002_segmentation.png")
    res = _cli("lsp", root, "--out", tmp_path / "ds", "--segmentation", tmp_path / "upi-s1h")
    assert res.exit_code == 0, res.output
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["im0001", "im0002"]
    it = ds.item(0)
    np.testing.assert_allclose(it.keypoints[COCO["left_knee"], :2], joints[:2, 4, 0], atol=1e-3)
    np.testing.assert_allclose(it.keypoints[COCO["right_wrist"], :2], joints[:2, 6, 0], atol=1e-3)
    assert it.keypoints[COCO["left_knee"], 2] == 1 and it.keypoints[COCO["right_knee"], 2] == 2
    assert (it.keypoints[:5, 2] == 0).all()  # LSP has no face joints
    m0, k0 = ds.load_mask(0)
    m1, k1 = ds.load_mask(1)
    assert k0 == "parts" and m0[3, 11] == 1 and m0[20, 9] == 5 and m0[0, 0] == 0
    assert k1 == "silhouette" and m1[3, 11] == 255


def test_lsp_extended_layout(tmp_path):
    root = tmp_path / "lspet"
    root.mkdir()
    j = np.zeros((14, 3, 2))
    j[:, :2] = np.random.default_rng(4).uniform(2, 20, (14, 2, 2))
    j[:, 2] = 1
    j[0, 2, 0], j[1, :, 0] = 0, [-50, 5, 0]  # right ankle invisible (inside); right knee invisible, outside
    scipy.io.savemat(root / "joints.mat", {"joints": j})
    for i in range(2):
        _image(root / f"im{i + 1:05d}.png", 24, 24, i)
    report = convert("lsp", root, tmp_path / "ds")
    assert report.dataset == "lspet"
    it = Dataset(tmp_path / "ds").item(0)
    assert it.keypoints[COCO["right_ankle"], 2] == 1 and it.keypoints[COCO["right_knee"], 2] == 0
    assert it.keypoints[COCO["left_hip"], 2] == 2
    scipy.io.savemat(root / "joints.mat", {"joints": np.zeros((2, 14, 2))})
    with pytest.raises(ConvertError, match=r"joints\.mat: joints: expected \(3, 14, N\)"):
        convert("lsp", root, tmp_path / "ds2")


# ---------------------------------------------------------------------------------------------- COCO


def test_coco_keypoints(tmp_path):
    root = tmp_path / "coco"
    _image(root / "val2017" / "000000000139.jpg", 40, 30)
    full = [float(x) for k in range(17) for x in (2 + k, 3 + k, 2)]
    few = [0.0] * 51
    few[15:18] = [10, 10, 2]
    anns = [
        {"id": 11, "image_id": 139, "category_id": 1, "iscrowd": 0, "keypoints": full, "num_keypoints": 17,
         "bbox": [1, 2, 30, 25], "area": 750},
        {"id": 12, "image_id": 139, "category_id": 1, "iscrowd": 0, "keypoints": few, "num_keypoints": 1,
         "bbox": [1, 2, 3, 4], "area": 12},
        {"id": 13, "image_id": 139, "category_id": 1, "iscrowd": 1, "keypoints": full, "num_keypoints": 17,
         "bbox": [1, 2, 3, 4], "area": 12},
        {"id": 14, "image_id": 285, "category_id": 1, "iscrowd": 0, "keypoints": full, "num_keypoints": 17,
         "bbox": [1, 2, 3, 4], "area": 12},
    ]  # fmt: skip
    images = [{"id": 139, "file_name": "000000000139.jpg", "width": 40, "height": 30},
              {"id": 285, "file_name": "000000000285.jpg", "width": 40, "height": 30}]  # fmt: skip
    (root / "annotations").mkdir()
    (root / "annotations" / "person_keypoints_val2017.json").write_text(
        json.dumps({"images": images, "annotations": anns, "categories": []})
    )
    report = convert("coco", root, tmp_path / "ds")
    ds = Dataset(tmp_path / "ds")
    assert ds.stems == ["000000000139_11"]
    assert report.skipped == [
        {"item": "000000000285_14", "reason": f"image {root / 'val2017/000000000285.jpg'} not found"}
    ]
    np.testing.assert_allclose(ds.keypoints[0].reshape(-1), full)
    np.testing.assert_allclose(ds.bboxes[0], [1, 2, 30, 25])
    r2 = convert("coco", root, tmp_path / "ds_all", ConvertConfig(coco_limbs_required=False))
    assert Dataset(tmp_path / "ds_all").stems == ["000000000139_11", "000000000139_12"] and r2.written == 2
    pycoco = pytest.importorskip("pycocotools.coco")
    c = pycoco.COCO(str(tmp_path / "ds" / "annotations.json"))
    (ann,) = c.loadAnns(c.getAnnIds())
    assert ann["keypoints"] == [int(x) if float(x).is_integer() else x for x in full]


def test_coco_missing_annotation_key(tmp_path):
    root = tmp_path / "coco"
    (root / "annotations").mkdir(parents=True)
    p = root / "annotations" / "person_keypoints_val2017.json"
    p.write_text(json.dumps({"images": [], "annotations": [{"id": 1, "image_id": 1}]}))
    res = _cli("coco", root, "--out", tmp_path / "ds")
    assert res.exit_code == 2 and res.output.strip().endswith(f"{p}: annotations[0].keypoints: missing key")
    p.write_text(json.dumps({"images": []}))
    with pytest.raises(ConvertError, match=r"person_keypoints_val2017\.json: annotations: missing key"):
        convert("coco", root, tmp_path / "ds")
