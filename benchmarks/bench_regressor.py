"""Speed of the proxy regressor on this machine; prints one JSON object.

inference: items/s of ``encode_proxy`` + forward at batch 64 (and forward alone), eval mode, no grad;
training: items/s of full training steps (augmentation, proxy, forward, every loss of the default
``TrainConfig`` incl. the coarse Anny body model, backward, Adam) on a generated 128-item dataset.

    .venv/bin/python benchmarks/bench_regressor.py [--threads 2] [--steps 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    import everybody as eb
    from everybody import regressor
    from everybody.regressor.model import Regressor
    from everybody.regressor.train_data import augment_batch, load_train_data
    from everybody.regressor.train_losses import compute_losses
    from everybody.synth.random_bodies import write_random_bodies

    body = eb.body.load("anny", topology="notoes_collapse10pc")
    B = args.batch
    res: dict[str, object] = {"machine": platform.processor() or platform.machine(), "threads": args.threads, "batch": B}

    reg = Regressor(mean_root=body.upright_orient, mean_shape=body.mean_shape(1)[0]).eval()
    res["parameters_M"] = round(sum(p.numel() for p in reg.parameters()) / 1e6, 3)
    g = torch.Generator().manual_seed(0)
    kp = torch.cat([torch.rand(B, 17, 2, generator=g) * 200 + 28, torch.full((B, 17, 1), 2.0)], -1)
    labels = torch.randint(0, 7, (B, 256, 256), dtype=torch.uint8, generator=g)
    boxes = regressor.crop_boxes(torch.tensor([[28.0, 28.0, 200.0, 200.0]]).expand(B, 4))
    cs, sig = reg.config.crop_size, reg.config.heatmap_sigma
    with torch.no_grad():
        reg(regressor.encode_proxy(kp, labels, boxes, cs, sig))  # warm-up
        t = time.perf_counter()
        for _ in range(args.steps):
            x = regressor.encode_proxy(kp, labels, boxes, cs, sig)
            reg(x)
        dt = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(args.steps):
            reg(x)
        dt_fwd = time.perf_counter() - t
    res["inference_items_per_s"] = round(args.steps * B / dt, 1)
    res["forward_only_items_per_s"] = round(args.steps * B / dt_fwd, 1)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bench"
        write_random_bodies(root, body, 2 * B, 256, focal=400.0, pose_std=0.15, transl_std=0.2, seed=0)
        cfg = regressor.TrainConfig(data=(str(root),), out=str(Path(tmp) / "x.pt"), batch_size=B, progress=False)
        data = load_train_data(cfg.data, reg.config, body)
        reg.train()
        opt = torch.optim.Adam(reg.parameters(), lr=1e-4)
        times = []
        for step in range(args.steps + 1):
            t = time.perf_counter()
            idx = torch.randperm(len(data), generator=torch.Generator().manual_seed(step))[:B]
            batch = augment_batch(data, idx, cfg, reg.config, torch.Generator().manual_seed(step))
            loss, _ = compute_losses(reg, body, data, idx, batch, cfg, torch.device("cpu"))
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t)
    res["train_items_per_s"] = round(B * args.steps / sum(times[1:]), 1)  # first step is warm-up
    res["train_body_batch"] = cfg.body_batch
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
