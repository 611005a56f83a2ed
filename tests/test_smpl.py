"""SMPL adapter on synthetic, structurally valid SMPL files (.pkl with sparse / fake-chumpy arrays, .npz).

The synthetic body: one closed ellipsoid (a convex hull of Fibonacci-sphere points) around each
of the 24 SMPL joints of a T-pose (Y up, facing +Z, subject's left = +X), 6890 vertices in all,
with the COCO face vertex ids (332, 2800, 6260, 583, 4071) moved onto the head ellipsoid.
"""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import roma
import scipy.sparse
import torch
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

import everybody.body
from everybody.body.keypoints import COCO17_NAMES
from everybody.body.smpl import (
    COCO_BODY_SMPL_JOINTS,
    COCO_FACE_VERTEX_IDS,
    SMPL_JOINT_TO_PART,
    SMPL_PARENTS,
    load_smpl,
)
from everybody.body.smpl_file import SMPLFileError, read_smpl_file
from everybody.rotations import axis_angle_to_rotmat, rot6d_to_rotmat

JOINTS = np.array(
    [
        [0.0, 0.90, 0.0], [0.09, 0.82, 0.0], [-0.09, 0.82, 0.0], [0.0, 1.00, 0.0], [0.10, 0.48, 0.0],
        [-0.10, 0.48, 0.0], [0.0, 1.12, 0.0], [0.10, 0.08, 0.0], [-0.10, 0.08, 0.0], [0.0, 1.22, 0.0],
        [0.10, 0.03, 0.10], [-0.10, 0.03, 0.10], [0.0, 1.42, 0.0], [0.07, 1.36, 0.0], [-0.07, 1.36, 0.0],
        [0.0, 1.56, 0.02], [0.17, 1.38, 0.0], [-0.17, 1.38, 0.0], [0.43, 1.38, 0.0], [-0.43, 1.38, 0.0],
        [0.68, 1.38, 0.0], [-0.68, 1.38, 0.0], [0.76, 1.38, 0.0], [-0.76, 1.38, 0.0],
    ]
)  # fmt: skip
RADII = np.array(
    [0.14, 0.09, 0.09, 0.13, 0.07, 0.07, 0.13, 0.05, 0.05, 0.14, 0.05, 0.05, 0.05, 0.06, 0.06, 0.10,
     0.05, 0.05, 0.04, 0.04, 0.035, 0.035, 0.04, 0.04]
)  # fmt: skip


def _fibonacci_sphere(k: int) -> np.ndarray:
    i = np.arange(k) + 0.5
    phi = np.arccos(1 - 2 * i / k)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], 1)


def _outward_hull(points: np.ndarray) -> np.ndarray:
    faces = ConvexHull(points).simplices.copy()
    tri = points[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = (normal * (tri.mean(1) - points.mean(0))).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return faces


def make_synthetic_smpl(per_joint: int = 287, seed: int = 0) -> tuple[dict, np.ndarray]:
    """A SMPL-format dict (dense arrays, posedirs (N,3,207)) and the per-vertex joint block ids."""
    rng = np.random.default_rng(seed)
    counts = np.full(24, per_joint)
    if per_joint == 287:
        counts[15] += 2  # 6890 vertices, SMPL's count
    verts, faces, block, volumes = [], [], [], []
    start = 0
    for j in range(24):
        radii = RADII[j] * np.array([1.0, 1.3, 0.8])
        pts = JOINTS[j] + _fibonacci_sphere(counts[j]) * radii
        f = _outward_hull(pts)
        volumes.append(ConvexHull(pts).volume)
        verts.append(pts)
        faces.append(f + start)
        block.append(np.full(counts[j], j))
        start += counts[j]
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    block = np.concatenate(block)
    n = len(v)
    perm = np.arange(n)
    if n == 6890:  # move the COCO face vertex ids onto the head ellipsoid
        head = np.nonzero(block == 15)[0]
        rel = v[head] - JOINTS[15]
        picks = {
            "nose": head[np.argmax(rel[:, 2])],
            "left_eye": head[np.argmax(rel[:, 2] + 0.8 * rel[:, 0] + 0.3 * rel[:, 1])],
            "right_eye": head[np.argmax(rel[:, 2] - 0.8 * rel[:, 0] + 0.3 * rel[:, 1])],
            "left_ear": head[np.argmax(rel[:, 0])],
            "right_ear": head[np.argmin(rel[:, 0])],
        }
        for name, old in picks.items():
            new = COCO_FACE_VERTEX_IDS[name]
            a, b = np.nonzero(perm == new)[0][0], np.nonzero(perm == old)[0][0]
            perm[a], perm[b] = perm[b], perm[a]
    inv = np.argsort(perm)  # perm[new] = old
    v, block, f = v[perm], block[perm], inv[f]

    weights = np.zeros((n, 24))
    weights[np.arange(n), block] = 0.85
    parents = np.array(SMPL_PARENTS)
    par = parents[block]
    weights[np.arange(n)[par >= 0], par[par >= 0]] += 0.15
    weights[block == 0, 0] = 1.0
    j_reg = np.zeros((24, n))
    j_reg[block, np.arange(n)] = 1.0
    j_reg /= j_reg.sum(1, keepdims=True)
    shapedirs = rng.normal(scale=0.005, size=(n, 3, 10))
    shapedirs[:, :, 0] = 0.1 * (v - v.mean(0))  # beta0 scales the body
    data = {
        "v_template": v,
        "shapedirs": shapedirs,
        "posedirs": rng.normal(scale=1e-3, size=(n, 3, 207)),
        "J_regressor": j_reg,
        "weights": weights,
        "kintree_table": np.stack([np.where(parents < 0, 4294967295, parents), np.arange(24)]).astype(
            np.int64
        ),
        "f": f.astype(np.uint32),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    data["_volume"] = float(np.sum(volumes))
    return data, block


def _write_pkl(path: Path, data: dict) -> None:
    out = {k: v for k, v in data.items() if not k.startswith("_")}
    out["J_regressor"] = scipy.sparse.csc_matrix(out["J_regressor"])
    with open(path, "wb") as fh:
        pickle.dump(out, fh, protocol=2)


def _write_chumpy_pkl(path: Path, data: dict) -> None:
    """Pickle arrays wrapped in a stand-in ``chumpy.ch.Ch`` class, as the official files are."""
    pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x: np.ndarray) -> None:
            self.x = x
            self._dirty_vars: set = set()
            self.label = None

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch, pkg.ch = Ch, mod
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        out = {k: v for k, v in data.items() if not k.startswith("_")}
        for key in ("v_template", "shapedirs", "posedirs", "weights"):
            out[key] = Ch(out[key])
        out["J"] = Ch(data["J_regressor"] @ data["v_template"])
        out["J_regressor"] = scipy.sparse.csc_matrix(out["J_regressor"])
        with open(path, "wb") as fh:
            pickle.dump(out, fh, protocol=2)
    finally:
        for k, m in saved.items():
            if m is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = m


def _write_npz(path: Path, data: dict) -> None:
    out = {k: v for k, v in data.items() if not k.startswith("_")}
    n = out["v_template"].shape[0]
    out["posedirs"] = out["posedirs"].reshape(n * 3, 207).T  # the (207, 3N) layout
    np.savez(path, **out)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("smpl")
    data, block = make_synthetic_smpl()
    paths = {
        "pkl": root / "SMPL_NEUTRAL.pkl",
        "chumpy": root / "chumpy_model.pkl",
        "npz": root / "SMPL_FEMALE.npz",
    }
    _write_pkl(paths["pkl"], data)
    _write_chumpy_pkl(paths["chumpy"], data)
    _write_npz(paths["npz"], data)
    return {"root": root, "data": data, "block": block, "paths": paths, "model": load_smpl(paths["pkl"])}


def reference_lbs(d: dict, pose: np.ndarray, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent numpy LBS (scipy rotations, a per-joint loop of 4x4 transforms)."""
    v = d["v_template"] + d["shapedirs"][:, :, :10] @ betas
    j = d["J_regressor"] @ v
    rot = Rotation.from_rotvec(pose).as_matrix()
    v = v + d["posedirs"] @ (rot[1:] - np.eye(3)).ravel()
    g = np.zeros((24, 4, 4))
    for k in range(24):
        t = np.eye(4)
        t[:3, :3] = rot[k]
        p = SMPL_PARENTS[k]
        t[:3, 3] = j[k] - (j[p] if p >= 0 else 0)
        g[k] = t if p < 0 else g[p] @ t
    a = g.copy()
    a[:, :3, 3] -= np.einsum("kab,kb->ka", g[:, :3, :3], j)
    tv = np.einsum("nk,kab->nab", d["weights"], a)
    return np.einsum("nab,nb->na", tv[:, :3, :3], v) + tv[:, :3, 3], g[:, :3, 3]


# ------------------------------------------------------------------------------------------------ tests


def test_all_file_variants_agree(world: dict) -> None:
    assert "chumpy" not in sys.modules
    m_pkl = world["model"]
    m_ch = load_smpl(world["paths"]["chumpy"])
    m_npz = load_smpl(world["paths"]["npz"], gender="female")
    assert "chumpy" not in sys.modules  # the stand-in never imports chumpy
    assert m_pkl.id == "smpl/neutral" and m_npz.id == "smpl/female"
    assert m_pkl.num_vertices == 6890 and m_pkl.faces.dtype == torch.long
    for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "faces", "face_parts"):
        assert torch.equal(getattr(m_pkl, name), getattr(m_ch, name)), name
        assert torch.equal(getattr(m_pkl, name), getattr(m_npz, name)), name
    assert np.allclose(m_pkl.v_template.numpy(), world["data"]["v_template"], atol=1e-6)


def test_zero_pose_reproduces_template(world: dict) -> None:
    m = world["model"]
    out = m(m.zero_pose(2), m.mean_shape(2), transl=torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]))
    vt = m.v_template
    assert torch.allclose(out.vertices[0], vt, atol=1e-6)
    assert torch.allclose(out.vertices[1], vt + torch.tensor([1.0, 2.0, 3.0]), atol=1e-5)
    assert torch.allclose(out.rest_vertices[1], vt, atol=1e-6)
    assert out.joints.shape == (2, 17, 3)


def test_matches_independent_reference(world: dict) -> None:
    m = load_smpl(world["paths"]["chumpy"], dtype=torch.float64)
    rng = np.random.default_rng(1)
    pose = rng.normal(scale=0.5, size=(24, 3))
    betas = rng.normal(size=10)
    out = m(torch.from_numpy(pose)[None], torch.from_numpy(betas)[None])
    ref_v, ref_j = reference_lbs(world["data"], pose, betas)
    assert np.abs(out.vertices[0].numpy() - ref_v).max() < 1e-9
    ref_coco = np.stack(
        [
            ref_v[COCO_FACE_VERTEX_IDS[n]] if n in COCO_FACE_VERTEX_IDS else ref_j[COCO_BODY_SMPL_JOINTS[n]]
            for n in COCO17_NAMES
        ]
    )
    assert np.abs(out.joints[0].numpy() - ref_coco).max() < 1e-9


def test_gradients_match_finite_differences(world: dict) -> None:
    m = load_smpl(world["paths"]["npz"], dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    pose = (0.4 * torch.randn(1, 24, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    shape = torch.randn(1, 10, generator=gen, dtype=torch.float64).requires_grad_()
    w_v = torch.randn(1, 6890, 3, generator=gen, dtype=torch.float64)
    w_j = torch.randn(1, 17, 3, generator=gen, dtype=torch.float64)

    def loss(p: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        out = m(p, s)
        return (out.vertices * w_v).sum() + (out.joints * w_j).sum()

    loss(pose, shape).backward()
    eps = 1e-6
    checks = [(pose, (0, 0, 1)), (pose, (0, 18, 2)), (pose, (0, 4, 0)), (shape, (0, 0)), (shape, (0, 7))]
    for tensor, idx in checks:
        grad = tensor.grad
        plus, minus = tensor.detach().clone(), tensor.detach().clone()
        plus[idx] += eps
        minus[idx] -= eps
        args_p = (plus, shape.detach()) if tensor is pose else (pose.detach(), plus)
        args_m = (minus, shape.detach()) if tensor is pose else (pose.detach(), minus)
        fd = (loss(*args_p) - loss(*args_m)) / (2 * eps)
        assert torch.isclose(grad[idx], fd, rtol=1e-5, atol=1e-7), (idx, grad[idx].item(), fd.item())
    # finite gradient at the identity pose (Rodrigues' small-angle branch)
    p0 = torch.zeros(1, 24, 3, dtype=torch.float64, requires_grad=True)
    loss(p0, shape.detach()).backward()
    assert torch.isfinite(p0.grad).all() and p0.grad.abs().sum() > 0


def test_batch_equals_items(world: dict) -> None:
    m = world["model"]
    gen = torch.Generator().manual_seed(3)
    pose = 0.5 * torch.randn(3, 24, 3, generator=gen)
    shape = torch.randn(3, 10, generator=gen)
    transl = torch.randn(3, 3, generator=gen)
    batch = m(pose, shape, transl)
    for i in range(3):
        one = m(pose[i : i + 1], shape[i : i + 1], transl[i : i + 1])
        assert torch.allclose(batch.vertices[i], one.vertices[0], atol=1e-5)
        assert torch.allclose(batch.joints[i], one.joints[0], atol=1e-5)
        assert torch.allclose(batch.rest_vertices[i], one.rest_vertices[0], atol=1e-6)


def test_parts(world: dict) -> None:
    m, block = world["model"], world["block"]
    vp = m.vertex_parts.numpy()
    assert set(vp.tolist()) == set(range(6)) and set(m.face_parts.tolist()) == set(range(6))
    assert np.array_equal(vp, np.array(SMPL_JOINT_TO_PART)[block])
    assert (vp[block == 15] == 0).all() and (vp[block == 12] == 0).all()  # head, neck -> head
    assert (vp[block == 13] == 1).all()  # collar -> torso
    assert (vp[block == 16] == 2).all() and (vp[block == 23] == 3).all()  # left shoulder / right hand
    assert (vp[block == 1] == 4).all() and (vp[block == 11] == 5).all()  # left hip / right foot
    # every face lies on one ellipsoid, so its majority part is that ellipsoid's part
    assert np.array_equal(m.face_parts.numpy(), vp[m.faces[:, 0].numpy()])


def test_coco_joints_near_body(world: dict) -> None:
    m = world["model"]
    gen = torch.Generator().manual_seed(5)
    out = m(0.3 * torch.randn(4, 24, 3, generator=gen), torch.randn(4, 10, generator=gen))
    d = torch.cdist(out.joints, out.vertices).amin(-1)  # (4, 17)
    assert d.max() < 0.15
    face_ids = [COCO_FACE_VERTEX_IDS[n] for n in COCO17_NAMES[:5]]
    assert torch.allclose(
        out.joints[:, :5], out.vertices[:, face_ids], atol=1e-6
    )  # face keypoints are vertices
    # rest pose: the effective vertex regressor reproduces the joints exactly
    rest = m(m.zero_pose(1), m.mean_shape(1))
    assert torch.allclose(m.coco_regressor @ rest.vertices[0], rest.joints[0], atol=1e-5)
    head = m.v_template[world["block"] == 15]
    assert (
        torch.cdist(rest.joints[0, :5], head, compute_mode="donot_use_mm_for_euclid_dist").amin(-1) < 1e-6
    ).all()


def test_user_coco_regressor_and_small_mesh(tmp_path: Path) -> None:
    data, block = make_synthetic_smpl(per_joint=20)
    path = tmp_path / "small.npz"
    _write_npz(path, data)
    with pytest.raises(SMPLFileError, match="6890"):
        load_smpl(path)
    reg = np.zeros((17, len(block)))
    for i, name in enumerate(COCO17_NAMES):
        j = COCO_BODY_SMPL_JOINTS.get(name, 15)
        reg[i, block == j] = 1.0 / (block == j).sum()
    np.save(tmp_path / "coco.npy", reg)
    m = load_smpl(path, coco_regressor=tmp_path / "coco.npy")
    out = m(m.zero_pose(1), m.mean_shape(1))
    assert torch.allclose(out.joints[0], torch.from_numpy(reg @ data["v_template"]).float(), atol=1e-5)
    assert m.coco_source == "user vertex regressor"
    np.save(tmp_path / "bad.npy", reg[:, :-1])
    with pytest.raises(SMPLFileError, match=r"bad\.npy.*\(17, 480\)"):
        load_smpl(path, coco_regressor=tmp_path / "bad.npy")


def test_upright_orient_faces_opencv_camera(world: dict) -> None:
    m = world["model"]
    pose = m.zero_pose(1)
    pose[0, 0] = m.upright_orient
    out = m(pose, m.mean_shape(1))
    j = out.joints[0]
    name = {n: i for i, n in enumerate(COCO17_NAMES)}
    assert j[name["nose"], 1] < j[name["left_hip"], 1] - 0.5  # head above hips: smaller image y
    assert j[name["left_shoulder"], 0] > j[name["right_shoulder"], 0]  # subject's left on image right
    head_center = out.vertices[0][torch.from_numpy(world["block"] == 15)].mean(0)
    assert j[name["nose"], 2] < head_center[2] - 0.05  # the face points at the camera (-z)


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda d: d.pop("weights"), "missing key 'weights'"),
        (lambda d: d.update(posedirs=d["posedirs"][:, :, :100]), "'posedirs' has shape"),
        (lambda d: d.update(J_regressor=d["J_regressor"][:20]), "'J_regressor' has shape"),
        (lambda d: d.update(shapedirs=d["shapedirs"][:, :, :5]), "'shapedirs' has shape"),
        (lambda d: d.update(f=d["f"].astype(np.int64) + 10_000), "'f' has vertex indices"),
        (lambda d: d.update(kintree_table=d["kintree_table"][:, ::-1].copy()), "'kintree_table'"),
    ],
)
def test_malformed_files_raise_clear_errors(tmp_path: Path, corrupt, message: str) -> None:
    data, _ = make_synthetic_smpl(per_joint=20)
    corrupt(data)
    path = tmp_path / "broken.pkl"
    _write_pkl(path, data)
    with pytest.raises(SMPLFileError, match=message) as info:
        read_smpl_file(path)
    assert "broken.pkl" in str(info.value) and "\n" not in str(info.value)


def test_unreadable_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_smpl(tmp_path / "nope.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(SMPLFileError, match="junk.pkl"):
        load_smpl(tmp_path / "junk.pkl")
    with open(tmp_path / "list.pkl", "wb") as fh:
        pickle.dump([1, 2], fh)
    with pytest.raises(SMPLFileError, match="expected a dict"):
        load_smpl(tmp_path / "list.pkl")
    with pytest.raises(ValueError, match="gender"):
        load_smpl(tmp_path / "nope.pkl", gender="other")


def test_registry_folder_and_device_moves(world: dict) -> None:
    m = everybody.body.load("smpl", model_path=world["root"], gender="female")  # finds SMPL_FEMALE.npz
    assert m.id == "smpl/female" and m.source.endswith("SMPL_FEMALE.npz")
    m64 = m.to(torch.float64)
    assert m64.v_template.dtype == torch.float64 and m64.faces.dtype == torch.long
    assert m64.zero_pose(2).dtype == torch.float64 and m64.mean_shape(3).shape == (3, 10)
    meta = m.to("meta")
    for name in ("faces", "vertex_parts", "face_parts", "v_template", "upright_orient"):
        assert getattr(meta, name).device.type == "meta", name
    params = world["model"].params_to_json(torch.zeros(24, 3), torch.zeros(10))
    assert list(params["shape"]) == [f"beta{i}" for i in range(10)] and len(params["pose"]) == 24


def test_anthropometry(world: dict, tmp_path: Path) -> None:
    m, data = world["model"], world["data"]
    shape = torch.zeros(2, 10)
    shape[1, 0] = 1.0  # beta0 scales the synthetic body by 1.1
    a = m.anthropometry(shape)
    v = data["v_template"]
    height = v[:, 1].max() - v[:, 1].min()
    assert np.isclose(a["height_m"][0].item(), height, rtol=1e-5)
    assert np.isclose(a["mass_kg"][0].item(), 985.0 * data["_volume"], rtol=1e-4)
    assert np.isclose(a["bmi"][0].item(), a["mass_kg"][0].item() / height**2, rtol=1e-6)
    assert np.isclose(a["height_m"][1].item(), 1.1 * height, rtol=1e-4)
    assert np.isclose(a["mass_kg"][1].item(), 1.1**3 * 985.0 * data["_volume"], rtol=1e-3)
    assert "waist_m" not in a  # no waist loop: no waist measurement
    loop = np.nonzero(world["block"] == 0)[0][:12]
    mw = load_smpl(world["paths"]["npz"], waist_loop=loop.tolist())
    pts = v[loop]
    expected = np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1).sum()
    assert np.isclose(mw.anthropometry(shape[:1])["waist_m"].item(), expected, rtol=1e-5)


def test_rotation_helpers() -> None:
    """The rotations SMPL, SPIN and VPoser use: half-angle Rodrigues, roma's inverse, SPIN's 6D layout."""
    gen = torch.Generator().manual_seed(0)
    rv = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    rv[0] = 0.0
    rv[1] = 1e-5
    ref = torch.from_numpy(Rotation.from_rotvec(rv.numpy()).as_matrix())
    assert torch.allclose(axis_angle_to_rotmat(rv, form="half_angle"), ref, atol=1e-12)
    rv_small = rv[torch.linalg.norm(rv, dim=-1) < np.pi]
    assert torch.allclose(roma.rotmat_to_rotvec(axis_angle_to_rotmat(rv_small, form="half_angle")), rv_small, atol=1e-9)
    r6 = torch.randn(10, 6, generator=gen, dtype=torch.float64)
    rm = rot6d_to_rotmat(r6, layout="spin")
    assert torch.allclose(
        rm @ rm.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(10, 3, 3), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(rm), torch.ones(10, dtype=torch.float64))
    # first column is the normalised first 6D column (rows of the (3, 2) reshape)
    a1 = r6.reshape(10, 3, 2)[..., 0]
    assert torch.allclose(rm[..., 0], a1 / a1.norm(dim=-1, keepdim=True))
