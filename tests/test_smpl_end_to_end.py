"""SMPL end to end on built fixtures: SSP-3D layout -> convert -> fit (--body smpl, SPIN network,
each pose prior) -> eval, plus the pieces it rests on (SPIN adapter, injected priors, one-line errors).

No licensed file exists here: the SMPL model is ``test_smpl``'s synthetic body (24 closed ellipsoids,
6890 vertices, SMPL's kinematic tree), the SPIN and VPoser v2 checkpoints have random weights in
the published layouts, and the SSP-3D folder is made from that SMPL body (keypoints projected,
silhouettes rendered), so the converted gt is exact.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from everybody.cli import app
from everybody.regressor.spin_hmr import SpinHMR
from test_priors_smpl import _randomised_vposer_state, _save_lightning, make_gmm
from test_smpl import JOINTS, _write_pkl, make_synthetic_smpl

RUNNER = CliRunner()
SIZE = 256  # SSP-3D images are 512 px; a smaller square keeps the rendering fast
FOCAL = 5000.0


def _spin_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """SpinHMR weights with random values; IEF starts upright in the camera (root = pi about X)."""
    from test_spin_hmr import random_spin_weights

    torch.manual_seed(seed)
    sd = random_spin_weights(SpinHMR().state_dict(), torch.Generator().manual_seed(seed + 1), bias_std=0.01)
    pose = sd["init_pose"].view(24, 6).clone()
    pose[0] = torch.tensor([1.0, 0.0, 0.0, -1.0, 0.0, 0.0])  # first two columns of diag(1, -1, -1)
    sd["init_pose"] = pose.view(1, 144)
    return sd


def _render_silhouette(model, pose: np.ndarray, betas: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(COCO-17 pixels (17, 2), silhouette (SIZE, SIZE) uint8 0/1) of one SMPL body in SSP-3D's camera."""
    from everybody import render
    from everybody.camera import project

    K = torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1]], dtype=torch.float32)[None]
    with torch.no_grad():
        out = model(torch.as_tensor(pose, dtype=torch.float32).view(1, 24, 3),
                    torch.as_tensor(betas, dtype=torch.float32)[None], torch.as_tensor(transl, dtype=torch.float32)[None])  # fmt: skip
        pix, depth = project(out.vertices, K)
        lab = render.hard_part_labels(pix, depth, model.faces, model.face_parts, (SIZE, SIZE))
        j = out.joints[0]
        kp = (K[0, :2, :2] @ (j[:, :2] / j[:, 2:]).T).T + K[0, :2, 2]
    return kp.numpy(), (lab[0] > 0).numpy().astype(np.uint8)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """SMPL model, SPIN / VPoser / GMM files and a 2-item SSP-3D folder, built once."""
    from everybody.body.smpl import load_smpl

    root = tmp_path_factory.mktemp("smpl_e2e")
    data, _ = make_synthetic_smpl()
    data["v_template"] = data["v_template"] - JOINTS[0]  # origin at the pelvis, as in SMPL's own files
    smpl = root / "SMPL_NEUTRAL.pkl"
    _write_pkl(smpl, data)
    torch.save({"model": _spin_state(), "optimizer": {}, "epoch": 1}, root / "spin.pt")
    vposer = root / "vposer" / "snapshots"
    vposer.mkdir(parents=True)
    _save_lightning(vposer / "V02_05_epoch=08_val_loss=0.03.ckpt", _randomised_vposer_state())
    with open(root / "gmm_08.pkl", "wb") as fh:
        pickle.dump(make_gmm(), fh, protocol=2)

    model = load_smpl(smpl)
    ssp = root / "ssp"
    (ssp / "images").mkdir(parents=True)
    (ssp / "silhouettes").mkdir()
    rng = np.random.default_rng(0)
    n = 2
    poses = rng.normal(scale=0.15, size=(n, 72)).astype(np.float32)
    poses[:, :3] = [np.pi, 0.0, 0.0]  # upright in the camera frame
    shapes = rng.normal(scale=1.5, size=(n, 10)).astype(np.float32)
    trans = np.array([[0.0, 0.1, 38.0], [0.05, 0.0, 40.0]], np.float32)  # about 200 px tall
    joints = np.zeros((n, 17, 3), np.float32)
    fnames = [f"img_{i:04d}.png" for i in range(n)]
    for i, fname in enumerate(fnames):
        kp, sil = _render_silhouette(model, poses[i], shapes[i], trans[i])
        joints[i, :, :2], joints[i, :, 2] = kp, 0.9
        img = rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
        img[sil > 0] = (200, 150, 120)
        Image.fromarray(img).save(ssp / "images" / fname)
        Image.fromarray(sil * 255).save(ssp / "silhouettes" / fname)
    np.savez(ssp / "labels.npz", fnames=np.array(fnames), joints2D=joints, shapes=shapes, poses=poses,
             cam_trans=trans, genders=np.array(["m", "f"]), bbox_centres=np.full((n, 2), SIZE / 2, np.float32),
             bbox_whs=np.full((n,), SIZE * 0.9, np.float32))  # fmt: skip
    return {"root": root, "smpl": smpl, "spin": root / "spin.pt", "vposer": root / "vposer",
            "gmm": root / "gmm_08.pkl", "ssp": ssp}  # fmt: skip


@pytest.fixture(scope="module")
def dataset(files: dict[str, Path]) -> Path:
    out = files["root"] / "ds"
    res = RUNNER.invoke(app, ["convert", "ssp3d", str(files["ssp"]), "--out", str(out), "--model-path", str(files["smpl"]),
                              "--limit", "1"])  # one item: the CLI fit below runs the recovery too  # fmt: skip
    assert res.exit_code == 0, res.output
    return out


FAST = ["--method", "omr", "--schedule", "1P1Q", "--iters", "2", "--batch", "2", "--no-recover"]


def _fit(files: dict[str, Path], data: Path, out: Path, *extra: str):
    return RUNNER.invoke(app, ["fit", str(data), "--out", str(out), "--body", "smpl", "--model-path", str(files["smpl"]),
                               "--checkpoint", str(files["spin"]), *FAST, *extra])  # fmt: skip


def test_convert_fit_eval_smpl(files: dict[str, Path], dataset: Path, tmp_path: Path) -> None:
    """The CLI: convert -> fit --body smpl --pose-prior gmm (SPIN network, 1P1Q, 2 iterations) -> eval.
    (The VPoser prior runs the same path through ``run_real_benchmark`` below.)"""
    from everybody.body.smpl import load_smpl

    prior = "gmm"
    extra = ["--pose-prior", prior, f"--{prior}-path", str(files[prior])]
    res = _fit(files, dataset, tmp_path / "fits", *extra)
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "fits" / "fits" / "summary.json").read_text())
    s = summary["settings"]
    assert s["body_model"] == "smpl" and s["pose_prior"] == prior and s["p_step"]["trainable"] == "all"
    assert s["p_step"]["lr"] == 1e-6  # the supplement's P-step: all weights at 1e-6
    assert [it["status"] for it in summary["items"]] == ["ok"], summary["items"]
    model = load_smpl(files["smpl"])
    for it in summary["items"]:
        z = np.load(tmp_path / "fits" / "fits" / f"{it['stem']}.npz")
        assert str(z["body_model"]) == "smpl/neutral"
        assert z["vertices"].shape == (6890, 3) and z["joints3d"].shape == (17, 3)
        params = json.loads(str(z["params"]))
        betas = torch.tensor(list(params["shape"].values()), dtype=torch.float32)[None]
        np.testing.assert_allclose(z["rest_vertices"], model.shaped(betas)[0].numpy(), atol=1e-5)  # zero pose
        assert "keypoints" in it["losses"] and "shape" in it["losses"]
    ev = RUNNER.invoke(app, ["eval", str(tmp_path / "fits"), "--gt", str(dataset), "--json"])
    out = json.loads(ev.stdout if hasattr(ev, "stdout") else ev.output)
    assert ev.exit_code == 0 and out["n_gt"] == 1 and out["n"] == 1, ev.output
    mean = out["mean"]
    assert mean["pve_t"] > 0 and mean["pa_mpjpe"] > 0 and mean["mpjpe"] > 0
    assert mean["pve_t_torso"] is not None  # SMPL's parts, loaded from the fits' model_path
    assert mean["fb_acc"] is not None  # the fit rendered with SMPL's faces against the silhouette


def _fast_cfg(files: dict[str, Path], **kw):
    from dataclasses import replace

    from everybody.fit.config import FitConfig

    cfg = FitConfig.preset("smpl", method="omr", schedule="1P1Q", model_path=str(files["smpl"]),
                           checkpoint=str(files["spin"]), mask_crop=64, **kw)  # fmt: skip
    return replace(cfg, p_step=replace(cfg.p_step, iters=2), q_step=replace(cfg.q_step, iters=2),
                   recovery=replace(cfg.recovery, enabled=False))  # fmt: skip


def test_benchmark_table1_layout_on_ssp3d(files: dict[str, Path], tmp_path: Path) -> None:
    """run_real_benchmark: convert (PVE-T subset with SMPL) + fit (VPoser prior) + eval, Table 1's layout."""
    from everybody.benchmark import format_real_benchmark, run_real_benchmark

    base = _fast_cfg(files, pose_prior="vposer", vposer_path=str(files["vposer"]))
    res = run_real_benchmark("ssp3d", files["ssp"], tmp_path / "work", base, batch_size=2, progress=False,
                             methods=["regressor", "omr+shape"])  # fmt: skip
    assert list(res["methods"]) == ["regressor", "omr+shape"] and res["pose_prior"] == "vposer"
    table = format_real_benchmark(res)
    assert table.splitlines()[0].startswith("Table 1 (SSP-3D)")
    assert "pve_t_torso" in table and "pa_mpjpe" in table and "omr+shape" in table
    assert res["n"] == 2 and res["converted"] == 2  # both bodies pass the PVE-T >= 22.5 mm subset rule
    for row in res["methods"].values():
        assert row["failures"] == 0 and row["pve_t"] > 0 and row["pa_mpjpe"] > 0
    summary = json.loads((tmp_path / "work" / "fits" / "omr+shape" / "fits" / "summary.json").read_text())
    assert summary["settings"]["pose_prior"] == "vposer" and summary["settings"]["shape_loss"] is True


def test_spin_adapter_under_vmap_matches_the_network(files: dict[str, Path]) -> None:
    """The P-step's per-sample copies (vmap over functional_call) give SPIN's own prediction, and
    predict_theta takes the RegressorOutput of the checkpoint loader as it is."""
    from everybody.fit.objective import Targets
    from everybody.fit.pstep import PerSampleRegressor
    from everybody.fit.theta import predict_theta
    from everybody.regressor.spin_adapter import load_spin_regressor
    from everybody.regressor.spin_hmr import load_spin_checkpoint

    net = load_spin_regressor(files["spin"])
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        direct = net(x)
        hmr = load_spin_checkpoint(files["spin"])(x)
        copies = PerSampleRegressor(net, 2, "all")(x)
    for k in ("pose", "shape", "cam"):
        torch.testing.assert_close(getattr(copies, k), getattr(direct, k), atol=1e-4, rtol=1e-4)
    boxes = torch.tensor([[100.0, 120.0, 200.0], [90.0, 100.0, 150.0]])
    K = torch.tensor([[FOCAL, 0, 128.0], [0, FOCAL, 128.0], [0, 0, 1]]).expand(2, 3, 3)
    t = Targets(keypoints=torch.zeros(2, 17, 3), K=K, boxes=boxes, proxy=x)
    a, b = predict_theta(hmr, t, 224), predict_theta(direct, t, 224)
    torch.testing.assert_close(a.pose, b.pose)
    torch.testing.assert_close(a.transl, b.transl)
    assert a.pose.shape == (2, 24, 3) and a.shape.shape == (2, 10)


def test_rgb_crop_follows_the_crop_convention() -> None:
    """crop_rgb samples pixel centres of the crop box (regressor.proxy's convention), black outside."""
    from everybody.regressor.spin_adapter import crop_rgb

    img = torch.zeros(1, 3, 8, 8)
    img[0, :, 2:4, 4:6] = 1.0  # a 2x2 white square, image pixels x 4..5, y 2..3
    crop = crop_rgb(img, torch.tensor([[5.0, 3.0, 4.0]]), 4)  # box x 3..7, y 1..5, 1 crop px = 1 image px
    assert crop[0, 0, 1:3, 1:3].eq(1).all() and crop[0, 0, 0].eq(0).all()
    assert crop_rgb([img[0]], torch.tensor([[100.0, 100.0, 4.0]]), 4).eq(0).all()  # outside: black


def test_objective_priors_are_injected() -> None:
    from everybody.body.smpl import SMPLBody  # noqa: F401 - the module the SMPL priors pair with
    from everybody.fit.objective import Objective
    from everybody.priors import AnnyPosePrior, AnnyShapePrior
    from everybody.priors_smpl import BetasPrior, BodyPoseL2Prior

    class _Body(torch.nn.Module):
        faces = torch.zeros(1, 3, dtype=torch.long)

    anny = Objective(_Body())
    assert isinstance(anny.pose_prior, AnnyPosePrior) and isinstance(anny.shape_prior, AnnyShapePrior)
    smpl = Objective(_Body(), pose_prior=BodyPoseL2Prior(), shape_prior=BetasPrior())
    assert isinstance(smpl.pose_prior, BodyPoseL2Prior) and smpl.shape_prior.mean.shape == (10,)
    pose = torch.zeros(2, 24, 3)
    pose[:, 0] = 3.0  # the global orientation is free
    assert smpl.pose_prior(pose).eq(0).all()


def _one_line_error(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    err = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(err) == 1, res.output
    for n in needles:
        assert n in err[0], err[0]


def test_wrong_or_missing_keys_give_one_line_errors(files: dict[str, Path], dataset: Path, tmp_path: Path) -> None:
    data, _ = make_synthetic_smpl(per_joint=40)
    data.pop("weights")
    bad_smpl = tmp_path / "SMPL_BAD.pkl"
    _write_pkl(bad_smpl, data)
    res = RUNNER.invoke(app, ["fit", str(dataset), "--out", str(tmp_path / "f1"), "--body", "smpl", "--model-path",
                              str(bad_smpl), "--checkpoint", str(files["spin"]), *FAST])  # fmt: skip
    _one_line_error(res, str(bad_smpl), "'weights'")

    sd = _spin_state()
    sd.pop("fc1.weight")
    bad_spin = tmp_path / "spin_bad.pt"
    torch.save({"model": sd}, bad_spin)
    res = _fit({**files, "spin": bad_spin}, dataset, tmp_path / "f2")
    _one_line_error(res, str(bad_spin), "fc1.weight")

    gmm = make_gmm()
    gmm.pop("covars")
    bad_gmm = tmp_path / "gmm_bad.pkl"
    with open(bad_gmm, "wb") as fh:
        pickle.dump(gmm, fh, protocol=2)
    res = _fit(files, dataset, tmp_path / "f3", "--pose-prior", "gmm", "--gmm-path", str(bad_gmm))
    _one_line_error(res, str(bad_gmm), "'covars'")

    vp = _randomised_vposer_state()
    vp["decoder_net.0.weight"] = vp["decoder_net.0.weight"][:, :16]
    bad_vp = tmp_path / "vposer_bad.ckpt"
    torch.save({"state_dict": {f"vp_model.{k}": v for k, v in vp.items()}}, bad_vp)
    res = _fit(files, dataset, tmp_path / "f4", "--pose-prior", "vposer", "--vposer-path", str(bad_vp))
    _one_line_error(res, str(bad_vp), "decoder_net.0.weight")

    res = RUNNER.invoke(app, ["fit", str(dataset), "--out", str(tmp_path / "f5"), "--body", "smpl",
                              "--checkpoint", str(files["spin"])])  # fmt: skip
    _one_line_error(res, "--model-path")
    res = _fit(files, dataset, tmp_path / "f6", "--pose-prior", "vposer")
    _one_line_error(res, "--vposer-path")
    res = RUNNER.invoke(app, ["label", str(dataset), "--out", str(tmp_path / "l1"), "--body", "smpl", "--model-path",
                              str(files["smpl"]), "--checkpoint", str(files["spin"]), "--workers", "2"])  # fmt: skip
    _one_line_error(res, "--body smpl", "--workers")


def test_benchmark_table2_layout_on_h36m(files: dict[str, Path], tmp_path: Path) -> None:
    """Human3.6M in SPIN's npz: converted, fitted, scored on the 3D keypoints of the annotations."""
    from dataclasses import replace

    from everybody.benchmark import format_real_benchmark, run_real_benchmark
    from everybody.fit.config import Plausibility
    from test_convert import _image, _spin_npz

    root = tmp_path / "h36m"
    names = ["images/S9_Directions_1.54138969_000001.jpg", "images/S9_Directions_1.54138969_000006.jpg"]
    for i, name in enumerate(names):
        _image(root / name, 48, 48, i)
    _spin_npz(root / "h36m_valid_protocol2.npz", names)  # random 2D keypoints: no body fits them well
    base = replace(_fast_cfg(files), plausibility=Plausibility(keypoint_residual=10.0))
    res = run_real_benchmark("h36m", root, tmp_path / "work", base, batch_size=2, progress=False,
                             methods=["regressor", "smplify-20"])  # fmt: skip
    table = format_real_benchmark(res)
    assert table.splitlines()[0].startswith("Table 2 (Human3.6M)") and "smplify-20" in table
    for row in res["methods"].values():
        assert row["failures"] == 0 and row["mpjpe"] > 0 and row["pa_mpjpe"] > 0
