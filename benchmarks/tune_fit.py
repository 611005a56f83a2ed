"""Fit settings on a validation split: one fit + eval per named override set; prints JSON.

Each override set changes a ``FitConfig`` preset (``--preset``, default "anny"): ``p_<field>`` / ``q_<field>`` (a ``PStepConfig`` /
``QStepConfig`` field: ``p_lr``, ``p_iters``, ``p_shape_lr_scale``, ``p_priors``, ``p_camera_scale``,
``p_first_shape_loss``, ``q_lr``, ``q_iters``, ...), ``sigma`` (L_shape blur, px^2), ``r_<field>`` (a ``SoftRenderConfig`` field of ``render.soft``, or a
``RenderSettings`` field), ``w_<term>`` (a ``LossWeights`` field) or any ``FitConfig`` field
(``method``, ``shape_loss``, ``schedule``, ``mask_crop``, ...); ``everybody.fit.config.override``
applies them. This is how the README's tuning
table was made (validation seeds 201 obese / 202 standard, never the test seeds):

    everybody synth VAL --split obese --n 32 --seed 201
    python benchmarks/tune_fit.py VAL '{"omr": {}, "th300": {"w_theta": 300}}' [--n 32] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="validation dataset directory")
    ap.add_argument("configs", help='JSON {"name": {override: value, ...}, ...}')
    ap.add_argument("--n", type=int, default=32, help="items (and batch size)")
    ap.add_argument("--checkpoint", default=None, help="regressor checkpoint (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--preset", default="anny", help="the FitConfig preset the overrides change (anny, nomask, paper)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from everybody import regressor as reg
    from everybody.evaluate import evaluate
    from everybody.fit import FitConfig, fit_dataset
    from everybody.fit.config import override

    net = reg.load(args.checkpoint) if args.checkpoint else reg.load_default()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, overrides in json.loads(args.configs).items():
            cfg = FitConfig.preset(args.preset)
            for k, v in overrides.items():
                cfg = override(cfg, k, v)
            out = Path(tmp) / name
            t = time.perf_counter()
            fit_dataset(args.data, out, cfg, regressor=net, batch_size=args.n, progress=False, limit=args.n)
            sec = (time.perf_counter() - t) / args.n
            mean = evaluate(out, args.data, progress=False)["mean"]
            rows[name] = {k: mean[k] for k in ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc", "miou")} | {"sec_per_item": sec}
            print(json.dumps({name: rows[name]}), flush=True)
    print(json.dumps({"data": args.data, "n": args.n, "threads": args.threads, "preset": args.preset,
                      "checkpoint": args.checkpoint or "shipped default", "results": rows}))


if __name__ == "__main__":
    main()
