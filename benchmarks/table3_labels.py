"""The paper's Table 3 analogue (issue 17, item 4): which mesh labels make the better retrained regressor?

One 2D-only pool (``make_label_pool.py``: obese and standard bodies, standard and wide poses, hidden
gt) is labelled by SMPLify, EFT and OMR 5P4Q, each with L_shape (the pool has part masks). The
shipped regressor is then retrained, from its own weights and with the same steps, learning rate and
data order, once per label set and once on no labels (the control), for every ``--seeds`` training
seed. Every regressor is scored on the obese (seed 1) and standard (seed 2) test splits, n = 100:
MPJPE, PA-MPJPE, PVE-T, PVE-T-SC and mIoU, with the mean and the spread (max - min) over seeds.

Arms: ``control`` (the synthetic training data only), ``smplify``, ``eft``, ``omr``, and
``<method>:pNN`` / ``<method>:X`` (those labels with ``everybody train --max-label-loss pNN`` / ``X``,
issue 18's label filter). Every step resumes: labels (``everybody label``'s own resume), training
(``everybody train``'s checkpoints) and scores (``WORK/scores/<arm>-s<seed>-<split>.json``). Rerun
the same command after a kill. It runs exactly these commands, one thread each:

    everybody label POOL --out WORK/labels-<method> --method <method> [--workers W]
    everybody train --data TRAIN,WORK/labels-<method>/dataset --out WORK/train/<arm>-s<seed>.pt \\
        --init default --lr LR --epochs 100 --max-steps STEPS --seed <seed> [--max-label-loss R]
    everybody fit TEST --out FITS --method regressor --checkpoint CKPT;  everybody eval FITS --gt TEST --json

    .venv/bin/python benchmarks/table3_labels.py --pool /work/data/pool5k --work /work/data/table3 \\
        --train /work/data/train,/work/data/train-wide --steps 1000 --seeds 1,2 --out benchmarks/results/table3.json

``--stage labels`` stops after the labels, ``--stage train`` after the training; ``--omr-labels DIR``
reuses an existing OMR labelling (e.g. ``make_label_pool.py --label``'s ``OUT/labels``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _jobs import EVERYBODY, REPO, one_thread_env  # benchmarks/_jobs.py

TESTS = (("obese", 1), ("standard", 2))  # the test seeds of everybody benchmark
METRICS = ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc", "miou")


def _run(cmd: list[str], what: str) -> str:
    """Run one ``everybody`` command (its stderr to ours, for the progress bars); its stdout, or exit
    naming ``what``."""
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    r = subprocess.run(cmd, env=one_thread_env(), cwd=REPO, stdout=subprocess.PIPE, text=True)
    # exit 1 of fit / label / eval: some items were not fitted, labelled or scored (recorded per item)
    if r.returncode not in (0, 1) or (r.returncode == 1 and cmd[3] not in ("fit", "eval", "label")):
        raise SystemExit(f"{what}: {cmd[3]} exited with {r.returncode}")
    return r.stdout


def parse_arm(arm: str) -> tuple[str | None, str | None]:
    """``control`` -> (None, None); ``omr`` -> ("omr", None); ``omr:p80`` -> ("omr", "p80")."""
    from everybody.fit.labels import LABELLERS

    method, _, rule = arm.partition(":")
    if method == "control":
        if rule:
            raise SystemExit(f"--arms {arm}: the control has no labels to filter")
        return None, None
    if method not in LABELLERS:
        raise SystemExit(f"--arms {arm}: expected control or one of {', '.join(LABELLERS)} (optionally :RULE)")
    return method, rule or None


def label(pool: Path, out: Path, method: str, workers: int | None) -> dict:
    """``everybody label`` the pool with ``method`` + L_shape (resumes); returns its labels.json summary."""
    done = out / "dataset" / "labels.json"
    cmd = [*EVERYBODY, "label", str(pool), "--out", str(out), "--method", method]
    if workers:
        cmd += ["--workers", str(workers)]
    t0 = time.time()
    _run(cmd, f"labels by {method}")
    summary = json.loads(done.read_text())
    summary["wall_s_this_run"] = round(time.time() - t0, 1)
    return summary


def train(data: list[Path], out: Path, seed: int, steps: int, lr: float, rule: str | None) -> Path:
    """Retrain from the shipped weights (resumes from ``out``); returns the checkpoint."""
    cmd = [*EVERYBODY, "train", "--data", ",".join(map(str, data)), "--out", str(out), "--init", "default",
           "--lr", str(lr), "--epochs", "100", "--max-steps", str(steps), "--seed", str(seed)]  # fmt: skip
    if rule:
        cmd += ["--max-label-loss", rule]
    _run(cmd, f"training {out.name}")
    return out


def score(ckpt: Path, test: Path, fits: Path, cache: Path) -> dict:
    """Mean metrics of the regressor ``ckpt`` on the test split ``test`` (cached in ``cache``)."""
    if cache.is_file():
        return json.loads(cache.read_text())
    _run([*EVERYBODY, "fit", str(test), "--out", str(fits), "--method", "regressor", "--checkpoint", str(ckpt)],
         f"fit {ckpt.name}")
    res = json.loads(_run([*EVERYBODY, "eval", str(fits), "--gt", str(test), "--json"], f"eval {ckpt.name}"))
    row = {k: res["mean"].get(k) for k in METRICS} | {"n": res["n"], "failures": len(res["failures"])}
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp")
    tmp.write_text(json.dumps(row))
    tmp.replace(cache)
    return row


def summarise(per_seed: dict[int, dict]) -> dict:
    """Mean and spread (max - min) over training seeds of every metric."""
    out: dict = {}
    for k in METRICS:
        v = np.asarray([r[k] for r in per_seed.values() if r.get(k) is not None], dtype=np.float64)
        out[k] = {"mean": round(float(v.mean()), 3), "spread": round(float(v.max() - v.min()), 3)} if v.size else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pool", type=Path, required=True, help="make_label_pool.py's OUT (OUT/pool is labelled)")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--train", default="/work/data/train,/work/data/train-wide", help="the synthetic training data")
    ap.add_argument("--arms", default="control,smplify,eft,omr")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--workers", type=int, default=None, help="label on Ray with N workers")
    ap.add_argument("--omr-labels", type=Path, default=None, help="an existing OMR labelling of the same pool")
    ap.add_argument("--stage", choices=("labels", "train", "score"), default="score", help="stop after this stage")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args()

    os.environ.update(one_thread_env())
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    specs = {a: parse_arm(a) for a in arms}
    seeds = [int(s) for s in args.seeds.split(",")]
    synthetic = [Path(p) for p in args.train.split(",")]
    pool = args.pool / "pool"
    if not (pool / "annotations.json").is_file():
        raise SystemExit(f"--pool {args.pool}: no pool/annotations.json (make it with make_label_pool.py)")

    result: dict = {"command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]), "pool": str(pool),
                    "steps": args.steps, "lr": args.lr, "seeds": seeds, "train": args.train, "labels": {},
                    "arms": {}}  # fmt: skip
    label_dirs: dict[str, Path] = {}
    for method in dict.fromkeys(m for m, _ in specs.values() if m):
        out = args.omr_labels if method == "omr" and args.omr_labels else args.work / f"labels-{method}"
        label_dirs[method] = out
        summary = label(pool, out, method, args.workers)
        result["labels"][method] = {"dir": str(out), "labeled": summary.get("labeled"),
                                    "dropped": len(summary.get("dropped", [])),
                                    "fit_wall_s": summary.get("run", {}).get("fit_wall_s")}  # fmt: skip
    if args.stage == "labels":
        print(json.dumps(result, indent=1))
        return

    from everybody.benchmark import dataset_dir

    tests = {split: dataset_dir(split, 100, seed) for split, seed in TESTS}
    for arm, (method, rule) in specs.items():
        data = synthetic + ([label_dirs[method] / "dataset"] if method else [])
        per_split: dict[str, dict[int, dict]] = {split: {} for split in tests}
        for seed in seeds:
            ckpt = train(data, args.work / "train" / f"{arm.replace(':', '-')}-s{seed}.pt", seed, args.steps,
                         args.lr, rule)  # fmt: skip
            if args.stage == "train":
                continue
            for split, test in tests.items():
                tag = f"{arm.replace(':', '-')}-s{seed}-{split}"
                per_split[split][seed] = score(ckpt, test, args.work / "fits" / tag,
                                               args.work / "scores" / f"{tag}.json")  # fmt: skip
        if args.stage == "score":
            result["arms"][arm] = {split: {"per_seed": rows, "summary": summarise(rows)} for split, rows in per_split.items()}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
