"""Renderer benchmark: prints ONE JSON object to stdout.

Soft six-part masks forward + backward at 128 and 256 px for the full and the coarse Anny
mesh at batch 1 and 16 (the default back end: the fused kernels), exact hard labels of the
full mesh at 256 px, the coarse body model's own forward + backward at batch 16 and the ratio
soft(coarse, 256 px, B=16) / body(coarse, B=16), at the default blur and at the fitting's.
``backends`` compares the fused kernels with the PyTorch reference (``SoftRenderConfig.backend``)
in the same run, interleaved, with the body model timed between them: coarse mesh at 256 px
B=16 (default blur) and at the fit's settings (128 px crop, sigma 0.05) at B=1, 16 and 32.
Bodies: mean shape, random mild poses, upright, 3 m from the camera, filling ~85 % of the
image height. Times are medians of wall-clock repeats, in ms; ``kernel_load_s`` is the
first call's load (or compile, on a cold warp cache) of the kernel module.

    .venv/bin/python benchmarks/bench_render.py [--threads 2] [--repeats 5]
"""

from __future__ import annotations

import everybody as eb  # first: its thread policy (passive OpenMP waiting) must precede torch

# isort: split
import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import best_of  # noqa: E402
from everybody import render  # noqa: E402
from everybody.camera import project


def _scene(model, batch: int, size: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pose = model.zero_pose(batch) + 0.15 * torch.randn(batch, model.num_joints, 3, generator=g)
    pose[:, 0] = model.upright_orient
    with torch.no_grad():
        v = model(pose, model.mean_shape(batch)).vertices
    v = v - (v.amax(1) + v.amin(1))[:, None] / 2
    v[..., 2] += 3.0
    f = 0.85 * size * 3.0 / 1.8
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    return project(v, K)


def _time(fn, repeats: int, warmup: int = 1) -> float:
    """Median wall time in ms."""
    return best_of(fn, repeats, warmup) * 1e3


def _soft_step(model, batch: int, size: int, cfg: render.SoftRenderConfig):
    pix, depth = _scene(model, batch, size)
    weight = torch.rand(batch, 6, size, size, generator=torch.Generator().manual_seed(1))

    def step() -> None:
        p = pix.clone().requires_grad_()
        d = depth.clone().requires_grad_()
        probs = render.soft_part_masks(p, d, model.faces, model.face_parts, (size, size), config=cfg)
        (probs * weight).sum().backward()

    return step


def bench_soft(model, batch: int, size: int, repeats: int, cfg: render.SoftRenderConfig | None = None) -> dict:
    ms = _time(_soft_step(model, batch, size, cfg or render.SoftRenderConfig()), repeats)
    return {"ms_per_call": round(ms, 2), "ms_per_image": round(ms / batch, 3)}


def _interleaved(fns: dict, repeats: int) -> dict:
    """Median ms of each function, timed in turns (a, b, c, a, b, c, ...) after one warm-up
    call each, so that a busy neighbour slows all of them alike."""
    for fn in fns.values():
        fn()
    times: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: sorted(v)[len(v) // 2] * 1e3 for k, v in times.items()}


def bench_backends(coarse, repeats: int, fit_sigma: float) -> dict:
    """Kernel vs reference, coarse mesh, with the coarse body's forward + backward (B=16) timed
    in the same turns; ratios to it."""
    body = _body_step(coarse, 16)
    out = {}
    for name, batch, size, sigma in (
        ("coarse_256px_B16_sigma1", 16, 256, 1.0),
        (f"coarse_128px_B1_sigma{fit_sigma}", 1, 128, fit_sigma),
        (f"coarse_128px_B16_sigma{fit_sigma}", 16, 128, fit_sigma),
        (f"coarse_128px_B32_sigma{fit_sigma}", 32, 128, fit_sigma),
    ):
        fns = {
            be: _soft_step(coarse, batch, size, render.SoftRenderConfig(sigma=sigma, backend=be))
            for be in ("kernel", "torch")
        }
        fns["body_B16"] = body
        ms = _interleaved(fns, repeats if batch < 32 else max(3, repeats // 2 + 1))
        out[name] = {
            "kernel_ms": round(ms["kernel"], 2),
            "torch_ms": round(ms["torch"], 2),
            "speedup": round(ms["torch"] / ms["kernel"], 2),
            "body_coarse_B16_ms": round(ms["body_B16"], 2),
            "kernel_over_body_B16": round(ms["kernel"] / ms["body_B16"], 2),
            "torch_over_body_B16": round(ms["torch"] / ms["body_B16"], 2),
        }
    return out


def bench_hard(model, batch: int, size: int, repeats: int) -> dict:
    pix, depth = _scene(model, batch, size)
    ms = _time(
        lambda: render.hard_part_labels(pix, depth, model.faces, model.face_parts, (size, size)), repeats
    )
    return {"ms_per_call": round(ms, 2), "ms_per_image": round(ms / batch, 3)}


def bench_hard_backends(model, repeats: int) -> dict:
    """Hard rasterisation (``render.hard.rasterize``), warp kernel against the torch reference,
    timed alternately: 256 px at B=16 and a photo-sized overlay (1200 x 1000 px, B=1)."""
    from everybody.render.hard import rasterize

    out = {}
    for name, batch, size in (("full_256px_B16", 16, 256), ("full_1200x1000px_B1", 1, 1200)):
        pix, depth = _scene(model, batch, size)
        hw = (size, size * 5 // 6) if batch == 1 else (size, size)
        fns = {be: (lambda be=be, pix=pix, depth=depth, hw=hw: rasterize(pix, depth, model.faces, hw, backend=be))
               for be in ("kernel", "torch")}  # fmt: skip
        ms = _interleaved(fns, repeats)
        out[name] = {"kernel_ms": round(ms["kernel"], 2), "torch_ms": round(ms["torch"], 2),
                     "speedup": round(ms["torch"] / ms["kernel"], 2)}  # fmt: skip
    return out


def _body_step(model, batch: int):
    g = torch.Generator().manual_seed(2)
    pose0 = model.zero_pose(batch) + 0.15 * torch.randn(batch, model.num_joints, 3, generator=g)
    shape0 = model.mean_shape(batch)

    def step() -> None:
        out = model(pose0.clone().requires_grad_(), shape0.clone().requires_grad_())
        out.vertices.sum().backward()

    return step


def bench_body(model, batch: int, repeats: int) -> float:
    return _time(_body_step(model, batch), repeats, warmup=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    eb.configure_threads(args.threads)
    full = eb.body.load("anny")
    coarse = eb.body.load("anny", topology="notoes_collapse10pc")
    from everybody.render import soft

    t = time.perf_counter()
    why = soft.kernel_unavailable("cpu")
    load_s = time.perf_counter() - t
    res: dict = {
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "kernel_available": why is None,
        "kernel_load_s": round(load_s, 3),
        "default_backend": "kernel" if why is None else f"torch ({why})",
        "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "soft_config": {
            k: getattr(render.SoftRenderConfig(), k) for k in ("sigma", "gamma", "eps", "chunk_pairs")
        },
        "soft_fwd_bwd": {},
    }
    for name, model in (("full", full), ("coarse", coarse)):
        for size in (128, 256):
            for batch in (1, 16):
                reps = args.repeats if batch == 1 else max(3, args.repeats // 2 + 1)
                res["soft_fwd_bwd"][f"{name}_{size}px_B{batch}"] = bench_soft(model, batch, size, reps)
    res["hard_labels_full_256px_B16"] = bench_hard(full, 16, 256, max(3, args.repeats // 2 + 1))
    res["hard_labels_full_256px_B1"] = bench_hard(full, 1, 256, args.repeats)
    res["hard_backends"] = bench_hard_backends(full, max(3, args.repeats // 2 + 1))
    body_ms = bench_body(coarse, 16, args.repeats)
    res["body_coarse_fwd_bwd_B16_ms"] = round(body_ms, 2)
    soft_ms = bench_soft(coarse, 16, 256, args.repeats)["ms_per_call"]
    res["soft_coarse_256px_B16_ms_same_run"] = soft_ms
    res["ratio_soft_coarse_256px_B16_over_body_coarse_B16"] = round(soft_ms / body_ms, 2)
    # the blur the fitting uses (FitConfig().render.soft.sigma): fewer face-pixel pairs
    from everybody.fit.config import FitConfig

    fit_sigma = FitConfig().render.soft.sigma
    fit_ms = bench_soft(coarse, 16, 256, args.repeats, render.SoftRenderConfig(sigma=fit_sigma))["ms_per_call"]
    res[f"soft_coarse_256px_B16_sigma{fit_sigma}_ms_same_run"] = fit_ms
    res[f"ratio_at_fit_sigma{fit_sigma}_over_body_coarse_B16"] = round(fit_ms / body_ms, 2)
    res["backends"] = bench_backends(coarse, args.repeats, fit_sigma) if why is None else {}
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    res["targets"] = {
        "ratio_max": 3.0,
        "hard_full_256px_ms_per_image_max": 50.0,
        "ratio_met": soft_ms / body_ms <= 3.0,
        "hard_met": res["hard_labels_full_256px_B16"]["ms_per_image"] <= 50.0,
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
