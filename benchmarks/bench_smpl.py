"""SMPL fitting speed: OMR 5P4Q + L_shape with the SPIN-layout network (ResNet-50 + IEF, every weight
fine-tuned, the supplement's P-step) and SMPL, seconds per image at batch 1 and 8, peak memory.

No licensed file is needed: the SMPL model is the tests' synthetic body (6890 vertices, 13 680 faces,
SMPL's kinematic tree; SMPL has 13 776 faces), the SPIN checkpoint has random weights (timing does not
depend on their values), and the images are SSP-3D-layout items rendered from that body (converted
with ``everybody convert ssp3d``). Times ``fit_batch`` (network, optimisation, soft rendering) on
targets built by ``build_targets`` (RGB crops); loading, recovery and writing are excluded.

20 iterations per step (the paper) cost about 2 minutes per image on one CPU thread, so the schedule
runs with ``--iters`` per step (default 2) and the 20-iteration time is extrapolated from the
per-iteration cost (batch 1, the difference between ``--iters`` and 1 iteration per step).
Peak memory: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) after each batch size.
Usage: OMP_NUM_THREADS=1 python benchmarks/bench_smpl.py [--iters 2] [--device cpu] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import everybody  # noqa: F401  - first: its thread policy applies before torch loads

# isort: split
import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_smpl import JOINTS, _write_pkl, make_synthetic_smpl  # noqa: E402 - the tests' synthetic SMPL body

SIZE, FOCAL = 512, 5000.0  # SSP-3D's image size and focal length


def _spin_checkpoint(path: Path) -> None:
    """A SPIN-layout checkpoint with random weights, IEF starting upright in the camera frame."""
    from everybody.regressor.spin_hmr import SpinHMR

    torch.manual_seed(0)
    sd = SpinHMR().state_dict()
    pose = sd["init_pose"].view(24, 6).clone()
    pose[0] = torch.tensor([1.0, 0.0, 0.0, -1.0, 0.0, 0.0])
    sd["init_pose"] = pose.view(1, 144)
    torch.save({"model": sd}, path)


def _ssp3d(root: Path, smpl_path: Path, n: int) -> None:
    """n SSP-3D-layout items rendered from the SMPL body: keypoints projected, silhouettes z-buffered."""
    from everybody import render
    from everybody.body.smpl import load_smpl
    from everybody.camera import project

    model = load_smpl(smpl_path)
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "silhouettes").mkdir()
    poses = rng.normal(scale=0.15, size=(n, 72)).astype(np.float32)
    poses[:, :3] = [np.pi, 0.0, 0.0]
    shapes = rng.normal(scale=1.5, size=(n, 10)).astype(np.float32)
    trans = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(18, 22, n)], 1).astype(np.float32)
    K = torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1]])[None]
    with torch.no_grad():
        out = model(torch.from_numpy(poses).view(n, 24, 3), torch.from_numpy(shapes), torch.from_numpy(trans))
        pix, depth = project(out.vertices, K.expand(n, 3, 3))
        lab = render.hard_part_labels(pix, depth, model.faces, model.face_parts, (SIZE, SIZE))
        j = out.joints
        kp = j[..., :2] / j[..., 2:] * FOCAL + SIZE / 2
    fnames = [f"img_{i:04d}.png" for i in range(n)]
    for i, f in enumerate(fnames):
        sil = (lab[i] > 0).numpy().astype(np.uint8)
        img = rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
        img[sil > 0] = (200, 150, 120)
        Image.fromarray(img).save(root / "images" / f)
        Image.fromarray(sil * 255).save(root / "silhouettes" / f)
    joints = np.concatenate([kp.numpy(), np.full((n, 17, 1), 0.9, np.float32)], -1)
    np.savez(root / "labels.npz", fnames=np.array(fnames), joints2D=joints, shapes=shapes, poses=poses,
             cam_trans=trans, genders=np.array(["m"] * n))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=2, help="iterations per step (the paper: 20)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        everybody.configure_threads(args.threads)

    from everybody.convert import ConvertConfig, convert
    from everybody.data import Dataset, load_batch
    from everybody.fit import FitConfig, build_targets, fit_batch
    from everybody.fit.objective import Objective
    from everybody.fit.setup import load_fit_models

    tmp = Path(tempfile.mkdtemp(prefix="bench_smpl_"))
    data, _ = make_synthetic_smpl()
    data["v_template"] = data["v_template"] - JOINTS[0]  # origin at the pelvis, as in SMPL's files
    _write_pkl(tmp / "SMPL_NEUTRAL.pkl", data)
    _spin_checkpoint(tmp / "spin.pt")
    _ssp3d(tmp / "ssp", tmp / "SMPL_NEUTRAL.pkl", 8)
    convert("ssp3d", tmp / "ssp", tmp / "ds", ConvertConfig())
    ds = Dataset(tmp / "ds")

    base = FitConfig.preset("smpl", method="omr", schedule="5P4Q", shape_loss=True,
                            model_path=str(tmp / "SMPL_NEUTRAL.pkl"), checkpoint=str(tmp / "spin.pt"))  # fmt: skip
    models = load_fit_models(base, args.device)
    objective = Objective(models.body, base.weights, base.render, pose_prior=models.pose_prior,
                          shape_prior=models.shape_prior)  # fmt: skip

    def run(batch: int, iters: int) -> float:
        cfg = replace(base, p_step=replace(base.p_step, iters=iters), q_step=replace(base.q_step, iters=iters))
        b = load_batch(ds, list(range(batch)), masks="labels", ragged=True, images=True)
        targets = build_targets(b, models.regressor, cfg.mask_crop, args.device)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fit_batch(targets, models.regressor, objective, cfg)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - t

    run(1, 1)  # warm-up (kernels, allocator)
    res: dict = {"benchmark": "bench_smpl", "method": "omr 5P4Q + L_shape", "network": "SPIN-layout ResNet-50 + IEF, "
                 "all weights (P-step lr 1e-6)", "body": "SMPL-format synthetic, 6890 vertices",
                 "iters_per_step": args.iters, "device": args.device, "threads": torch.get_num_threads(),
                 "cpu": platform.processor() or platform.machine(), "torch": torch.__version__}  # fmt: skip
    if args.device.startswith("cuda"):
        res["gpu"] = torch.cuda.get_device_name()
    t1 = run(1, 1)
    tk = run(1, args.iters)
    per_iter = (tk - t1) / max(args.iters - 1, 1)  # one iteration of all 9 steps, one image
    res["batch_1"] = {"sec_per_image": tk, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    t8 = run(8, args.iters)
    res["batch_8"] = {"sec_per_image": t8 / 8, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    res["sec_per_schedule_iteration_batch_1"] = per_iter
    est1 = tk + (20 - args.iters) * per_iter
    res["estimated_20_iters"] = {"batch_1_sec_per_image": est1, "batch_8_sec_per_image": est1 * (t8 / 8) / tk}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
