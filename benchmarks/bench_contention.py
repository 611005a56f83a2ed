"""Speed beside a busy neighbour: prints ONE JSON object to stdout.

Runs ``bench_hard`` (exact part labels of the full mesh, 256 px, B=1; see bench_render.py) and a
short OMR fit (1P1Q, 5 iterations per step, L_shape on, a batch of 4 synthetic obese items) in
a fresh worker process, first alone and then while a second process keeps one core busy (a
Python busy loop), and reports both figures and their ratio (target: within 2.5x, what losing
one of two cores costs at most). Each thread policy runs in its own worker because OpenMP reads
its wait policy once, when torch loads it:

* ``passive`` (everybody's policy, ``everybody.threads``): ``import everybody`` before torch,
  ``OMP_WAIT_POLICY=PASSIVE``, as many threads as CPUs available (affinity, cgroup quota);
* ``default``: torch imported first with OpenMP's defaults (spinning waits), torch's own thread
  count; what every run got before issue 16.

    .venv/bin/python benchmarks/bench_contention.py [--policies passive,default] [--repeats 15] [--items 4]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _worker(policy: str, repeats: int, items: int) -> dict:
    """Runs in the child: the two measurements under ``policy``."""
    if policy == "default":
        import torch  # noqa: F401 - first, so that OpenMP starts with its own defaults
    import everybody as eb  # the passive policy applies here when torch is not loaded yet

    # isort: split
    import torch

    sys.path.insert(0, str(HERE))
    from dataclasses import replace

    from bench_render import bench_hard

    full = eb.body.load("anny")
    out = {
        "threads": torch.get_num_threads(),
        "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY") if policy != "default" else "(OpenMP default)",
        "bench_hard_ms": bench_hard(full, 1, 256, repeats)["ms_per_call"],
    }
    from everybody import regressor as reg
    from everybody.benchmark import dataset_dir
    from everybody.data import Dataset, load_batch
    from everybody.fit import FitConfig, Objective, build_targets, fit_batch

    base = FitConfig()
    cfg = replace(
        base, method="omr", schedule="1P1Q", p_step=replace(base.p_step, iters=5), q_step=replace(base.q_step, iters=5)
    )
    ds = Dataset(dataset_dir("obese", items, 301))
    net = reg.load_default()
    body = eb.body.load("anny", topology=base.loss_topology)
    objective = Objective(body, base.weights, base.render)
    targets = build_targets(load_batch(ds, list(range(items))), net, base.mask_crop, "cpu")
    fit_batch(targets, net, objective, replace(cfg, schedule="1P0Q"))  # warm-up: one-off loads
    times = []
    for _ in range(3):
        t = time.perf_counter()
        fit_batch(targets, net, objective, cfg)
        times.append(time.perf_counter() - t)
    out["omr_fit_s_per_image"] = sorted(times)[1] / items
    return out


def _run_worker(policy: str, repeats: int, items: int) -> dict:
    env = dict(os.environ)
    if policy == "default":
        for k in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "EVERYBODY_THREADS"):
            env.pop(k, None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", policy, "--repeats", str(repeats), "--items", str(items)]
    res = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="passive,default")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--items", type=int, default=4)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.repeats, args.items)))
        return
    from everybody.threads import available_cpus, cgroup_cpu_limit

    res: dict = {
        "benchmark": "contention",
        "available_cpus": available_cpus(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cgroup_cpu_limit": cgroup_cpu_limit(),
        "neighbour": "one Python busy-loop process",
        "policies": {},
    }
    worst = 0.0
    for policy in args.policies.split(","):
        alone = _run_worker(policy, args.repeats, args.items)
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            time.sleep(0.5)
            beside = _run_worker(policy, args.repeats, args.items)
        finally:
            busy.kill()
            busy.wait()
        row = {"threads": alone["threads"], "OMP_WAIT_POLICY": alone["OMP_WAIT_POLICY"]}
        for key, label in (("bench_hard_ms", "bench_hard_full_256px_B1_ms"), ("omr_fit_s_per_image", "omr_1P1Q_fit_s_per_image")):
            a, b = alone[key], beside[key]
            row[label] = {"alone": round(a, 4), "beside_busy": round(b, 4), "ratio": round(b / a, 2)}
            if policy == "passive":
                worst = max(worst, b / a)
        res["policies"][policy] = row
    res["target_ratio_max"] = 2.5
    res["met"] = worst <= 2.5 if "passive" in res["policies"] else None
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
