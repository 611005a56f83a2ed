"""Labelling speed on Ray against one process: prints ONE JSON object to stdout.

Makes a 2D-only pool (``everybody synth --split pool``), then labels it (``label_pool``, OMR with
the default fit settings unless ``--schedule`` / ``--iters`` say otherwise) four times, each in a
fresh process so that its thread settings apply when torch loads:

* ``single_2threads``: today's ``everybody label`` in one process with 2 torch threads;
* ``single_1thread``: the same with 1 thread (the baseline of the overhead figure);
* ``ray_1worker`` / ``ray_2workers``: ``everybody label --workers N`` (a local Ray instance, one
  torch thread per worker).

With ``--repeats R`` the configurations run R times, interleaved, and each shows its median run
(by wall time) and ``walls_s``, every run's wall time. Per run: ``wall_s`` (the whole labelling call: Ray start-up, fitting, labelled dataset),
``labels_per_s`` (items / wall_s), ``fit_s`` (the items' own fit time, the sum of summary.json's
``seconds``), for Ray also ``init_s`` (ray.init), ``worker_start_s`` (first shard submitted to the
first task started, plus a worker's loading of the pool, regressor and body), ``steady_labels_per_s``
(items / the time from the first shard submitted to the last committed, less ``worker_start_s``). ``ray_overhead_1worker``: the time Ray adds per
item at 1 worker, ``(wall - fit_s)`` of ``ray_1worker`` minus that of ``single_1thread``, divided
by the items, with and without the one-time start-up (init_s + worker_start_s), and as a fraction
of ``single_1thread``'s wall time per item.

    .venv/bin/python benchmarks/bench_label_ray.py [--n 16] [--batch 4] [--size 256] [--schedule 5P4Q]
        [--iters N] [--runs single_2threads,single_1thread,ray_1worker,ray_2workers] [--repeats 1] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUNS = ("single_2threads", "single_1thread", "ray_1worker", "ray_2workers")


def _child(args: argparse.Namespace) -> dict:
    """Runs in a fresh process: one labelling run, its figures."""
    from dataclasses import replace

    from everybody.data import read_fits
    from everybody.fit.config import FitConfig
    from everybody.fit.label_ray import RayConfig
    from everybody.fit.labels import label_pool

    cfg = FitConfig(schedule=args.schedule)
    if args.iters:
        cfg = replace(cfg, p_step=replace(cfg.p_step, iters=args.iters), q_step=replace(cfg.q_step, iters=args.iters))
    ray_cfg = RayConfig(workers=1 if args.child == "ray_1worker" else 2) if args.child.startswith("ray") else None
    t0 = time.perf_counter()
    summary = label_pool(args.pool, args.out, cfg, ray=ray_cfg, batch_size=args.batch, progress=False)
    wall = time.perf_counter() - t0
    import torch

    items = read_fits(Path(args.out) / "fits").items
    fit_s = sum(float(it.get("seconds") or 0.0) for it in items)
    n = len(items)
    res = {"items": n, "labeled": summary["labeled"], "threads": torch.get_num_threads(), "wall_s": round(wall, 3),
           "labels_per_s": round(n / wall, 4), "fit_s": round(fit_s, 3)}  # fmt: skip
    run = summary["run"]
    if run.get("engine") == "ray":
        start = run["first_start_s"] + run["setup_s"] / max(run["workers"], 1)  # workers start in parallel
        steady = max(run["wall_s"] - start, 1e-9)
        res.update(workers=run["workers"], init_s=round(run["init_s"], 3), worker_start_s=round(start, 3),
                   engine_wall_s=round(run["wall_s"], 3), commit_s=round(run["commit_s"], 4),
                   steady_labels_per_s=round(n / steady, 4))  # fmt: skip
    return res


def _run(name: str, pool: Path, work: Path, args: argparse.Namespace) -> dict:
    threads = "2" if name == "single_2threads" else "1"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(OMP_NUM_THREADS=threads, EVERYBODY_THREADS=threads, OMP_WAIT_POLICY="PASSIVE")
    out = work / name
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, __file__, "--child", name, "--pool", str(pool), "--out", str(out), "--batch",
           str(args.batch), "--schedule", args.schedule] + (["--iters", str(args.iters)] if args.iters else [])  # fmt: skip
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        raise SystemExit(f"{name}: exit {p.returncode}: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=16, help="pool items")
    ap.add_argument("--batch", type=int, default=4, help="items per batch (= per Ray shard)")
    ap.add_argument("--size", type=int, default=256, help="image side in pixels")
    ap.add_argument("--seed", type=int, default=700, help="pool seed (not a test or validation seed)")
    ap.add_argument("--schedule", default="5P4Q")
    ap.add_argument("--iters", type=int, default=0, help="iterations per step (0: the default 20)")
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--repeats", type=int, default=1, help="runs per configuration (interleaved; the median is shown)")
    ap.add_argument("--keep", default=None, help="work directory to keep (default: a temporary one)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--pool", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args)))
        return
    runs = [r for r in args.runs.split(",") if r]
    bad = [r for r in runs if r not in RUNS]
    if bad:
        raise SystemExit(f"--runs {bad[0]!r}: expected some of {', '.join(RUNS)}")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_label_ray_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        from everybody.synth import SynthConfig, generate
        from everybody.threads import available_cpus

        pool = work / "pool"
        generate(pool, split="pool", n=args.n, seed=args.seed, config=SynthConfig(image_size=args.size),
                 progress=False)  # fmt: skip
        load = os.getloadavg()
        res: dict = {"benchmark": "label_ray", "n": args.n, "batch": args.batch, "size": args.size,
                     "schedule": args.schedule, "iters": args.iters or 20, "cpus": available_cpus(),
                     "loadavg_before": [round(x, 2) for x in load]}  # fmt: skip
        tries: dict[str, list[dict]] = {name: [] for name in runs}
        for _ in range(args.repeats):  # interleaved, so that a neighbour's load falls on every configuration
            for name in runs:
                tries[name].append(_run(name, pool, work, args))
        for name, rs in tries.items():
            rs.sort(key=lambda r: r["wall_s"])
            res[name] = dict(rs[(len(rs) - 1) // 2], walls_s=[r["wall_s"] for r in rs])  # the median run
        res["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
        s1, r1 = res.get("single_1thread"), res.get("ray_1worker")
        if s1 and r1:
            extra = (r1["wall_s"] - r1["fit_s"]) - (s1["wall_s"] - s1["fit_s"])
            startup = r1["init_s"] + r1["worker_start_s"]
            per_item = s1["wall_s"] / s1["items"]
            res["ray_overhead_1worker"] = {
                "per_item_s": round(extra / r1["items"], 4),
                "fraction": round(extra / r1["items"] / per_item, 4),
                "per_item_s_after_startup": round((extra - startup) / r1["items"], 4),
                "fraction_after_startup": round((extra - startup) / r1["items"] / per_item, 4),
            }
        for name in ("ray_1worker", "ray_2workers"):
            base = res.get("single_2threads")
            if base and name in res:
                res[f"{name}_speedup_vs_single_2threads"] = round(base["wall_s"] / res[name]["wall_s"], 3)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
