"""Mesh labels on Ray (issue 18): a 2-worker local cluster on loopback, against the single-process labels.

One pool of 6 items (item 4's mask is corrupt) is labelled once in one process (the reference) and
on Ray in several ways: uninterrupted, with a worker killed mid-run, and with the driver killed
mid-run then rerun. The in-process runs share one local Ray instance (2 CPUs) so that its workers
start once; the killed driver is a subprocess with its own instance.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ray
import torch
from typer.testing import CliRunner

from everybody.cli import app
from everybody.data import Dataset, read_fits
from everybody.data.labels import keep_labels, parse_label_rule
from everybody.fit import label_ray
from everybody.fit.config import FitConfig
from everybody.fit.label_ray import RayConfig, fit_pool_ray
from everybody.fit.labels import label_pool
from everybody.fit.pstep import PStepConfig
from everybody.fit.qstep import QStepConfig
from everybody.fit.recover import RecoveryConfig
from everybody.synth import SynthConfig, generate

N = 6
CORRUPT = "pool_000004"
TOL = 1e-4  # metres


def _fast() -> FitConfig:
    return FitConfig(schedule="1P1Q", p_step=PStepConfig(iters=2, lr=1e-4, trainable="head"),
                     q_step=QStepConfig(iters=2, lr=1e-2), recovery=RecoveryConfig(iters=2))  # fmt: skip


@pytest.fixture(scope="module")
def pool(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ray") / "pool"
    generate(root, split="pool", n=N, seed=9, config=SynthConfig(image_size=128, batch_size=N), progress=False)
    (root / "masks" / f"{CORRUPT}.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    return root


def _single_process(pool: Path, batch: int) -> Path:
    """Today's label in this process, with one thread like a Ray worker (a fit can depend on the
    thread count and its batch beyond float noise: see everybody.fit.label_ray)."""
    out = pool.parent / f"single_b{batch}"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        label_pool(pool, out, _fast(), batch_size=batch, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.fixture(scope="module")
def single(pool) -> Path:
    return _single_process(pool, 3)


@pytest.fixture(scope="module")
def session():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
             _system_config={"worker_niceness": 0})  # fmt: skip
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_run(session, pool) -> Path:
    out = pool.parent / "ray2"
    label_pool(pool, out, _fast(), ray=RayConfig(workers=2, flush_interval_s=0), batch_size=3, progress=False)
    return out


def _labels(out: Path) -> dict:
    return json.loads((out / "dataset" / "labels.json").read_text())


def _assert_same_labels(a: Path, b: Path) -> None:
    """Item for item: the same statuses, and fits / labels equal up to float tolerance."""
    fa, fb = read_fits(a / "fits"), read_fits(b / "fits")
    assert sorted(fa.stems) == sorted(fb.stems) == sorted(f"pool_{i:06d}" for i in range(N))
    sa, sb = {it["stem"]: it["status"] for it in fa.items}, {it["stem"]: it["status"] for it in fb.items}
    assert sa == sb
    for stem in fa.ok_stems:
        ga, gb = fa.load(stem), fb.load(stem)
        for key in ("joints3d", "vertices", "rest_vertices", "K"):
            np.testing.assert_allclose(ga[key], gb[key], atol=TOL, err_msg=f"{stem} {key}")
        for key in ("pose", "shape"):
            va, vb = ga["params"][key], gb["params"][key]
            va = list(va.values()) if isinstance(va, dict) else va
            vb = list(vb.values()) if isinstance(vb, dict) else vb
            np.testing.assert_allclose(np.asarray(va, float), np.asarray(vb, float), atol=TOL, err_msg=f"{stem} {key}")
    da, db = Dataset(a / "dataset"), Dataset(b / "dataset")
    assert da.stems == db.stems and len(set(da.stems)) == len(da.stems)  # each label once, in pool order
    la, lb = _labels(a), _labels(b)
    assert [(r["stem"], r["status"]) for r in la["items"]] == [(r["stem"], r["status"]) for r in lb["items"]]
    for ra, rb in zip(la["items"], lb["items"], strict=True):
        if ra["label_loss"] is not None:
            assert ra["label_loss"] == pytest.approx(rb["label_loss"], rel=1e-3, abs=1e-3)


def _descendants(pid: int) -> list[int]:
    """Process ids below ``pid`` (children, grandchildren, ...), from /proc."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{t}/children").read_text().split()
            except OSError:
                continue
            for k in map(int, kids):
                out.append(k)
                todo.append(k)
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _kill_all(pids: list[int]) -> None:
    """SIGKILL the given processes (all started by this test) and wait until they are gone."""
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    deadline = time.time() + 20
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() and "Z" not in _state(p) for p in pids):
        time.sleep(0.1)


def _stat_field(pid: int, k: int) -> str | int | None:
    """Field k (0 = state, 16 = priority, 18 = nice) of /proc/PID/stat after the command name."""
    try:
        v = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[k]
    except (OSError, IndexError):
        return None
    return int(v) if v.lstrip("-").isdigit() else v


def _state(pid: int) -> str:
    return str(_stat_field(pid, 0) or "X")


def _summary_count(out: Path) -> int:
    path = out / "fits" / "fits" / "summary.json"
    try:
        return len(json.loads(path.read_text())["items"])
    except (OSError, ValueError, KeyError):
        return 0


def test_two_workers_equal_single_process(single, ray_run):
    _assert_same_labels(single, ray_run)
    run = _labels(ray_run)["run"]
    assert run["engine"] == "ray" and run["workers"] == 2 and run["items"] == N and run["shards"] == 2
    assert run["failed_shards"] == 0 and run["split_shards"] == 0


def test_corrupt_item_is_recorded_and_its_shard_goes_on(single, ray_run):
    for out in (single, ray_run):
        fits = read_fits(out / "fits")
        assert fits.status(CORRUPT) == "failed" and CORRUPT in fits.failed
        assert "png" in fits.failed[CORRUPT].lower() or "image" in fits.failed[CORRUPT].lower()
        # its shard was pool_000003..5: the two others are labelled
        assert fits.status("pool_000003") == "ok" and fits.status("pool_000005") == "ok"
        lab = {r["stem"]: r for r in _labels(out)["items"]}
        assert lab[CORRUPT]["status"] == "dropped" and lab[CORRUPT]["fit_status"] == "failed" and lab[CORRUPT]["error"]
        assert CORRUPT not in Dataset(out / "dataset").stems
        assert len(Dataset(out / "dataset")) == N - 1


def test_labels_carry_their_losses(ray_run):
    lab = _labels(ray_run)
    w = lab["label_loss"]["weights"]
    assert w == {"keypoints": 1.0, "shape": 2000.0}
    fits = {it["stem"]: it for it in read_fits(ray_run / "fits").items}
    for r in lab["items"]:
        assert set(r) >= {"stem", "status", "fit_status", "seconds", "losses", "loss_2d", "loss_shape", "label_loss"}
        if r["status"] != "labeled":
            continue
        assert r["seconds"] > 0 and r["losses"] == pytest.approx(fits[r["stem"]]["losses"])
        assert r["loss_2d"] == r["losses"]["keypoints"] and r["loss_shape"] == r["losses"]["shape"] > 0
        assert r["label_loss"] == pytest.approx(r["loss_2d"] + 2000.0 * r["loss_shape"])
        with np.load(ray_run / "dataset" / "gt" / f"{r['stem']}.npz", allow_pickle=False) as z:
            carried = json.loads(str(z["label_losses"]))
        assert carried["label_loss"] == pytest.approx(r["label_loss"]) and carried["loss_2d"] == r["loss_2d"]
    assert set(lab["label_loss"]["percentiles"]) == {"p10", "p50", "p90", "p99"}


def test_worker_killed_mid_run(session, pool, single, tmp_path):
    killed: list[int] = []
    stop = threading.Event()

    def killer() -> None:  # kill -9 the first worker caught fitting a shard
        while not stop.is_set() and not killed:
            for p in _descendants(os.getpid()):
                if _cmdline(p).startswith("ray::fit_shard"):
                    os.kill(p, signal.SIGKILL)
                    killed.append(p)
                    return
            time.sleep(0.005)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    try:
        label_pool(pool, tmp_path / "out", _fast(), ray=RayConfig(workers=2, flush_interval_s=0), batch_size=3,
                   progress=False)  # fmt: skip
    finally:
        stop.set()
        th.join(5)
    assert killed, "no worker was caught fitting a shard"
    assert not Path(f"/proc/{killed[0]}").exists() or _state(killed[0]) == "Z"
    run = _labels(tmp_path / "out")["run"]
    assert run["failed_shards"] == 0 and run["items"] == N
    _assert_same_labels(single, tmp_path / "out")  # nothing lost, nothing twice


DRIVER = """
import sys, time
from everybody.fit import label_ray
from everybody.fit.labels import label_pool
from everybody.fit.pstep import PStepConfig
from everybody.fit.recover import RecoveryConfig
from everybody.fit.qstep import QStepConfig
from everybody.fit.config import FitConfig

commit = label_ray._commit
def slow_commit(*args, **kw):  # a slow driver, so that the test can kill it between two commits
    n = commit(*args, **kw)
    time.sleep(0.7)
    return n
label_ray._commit = slow_commit
cfg = FitConfig(schedule="1P1Q", p_step=PStepConfig(iters=2, lr=1e-4, trainable="head"),
                q_step=QStepConfig(iters=2, lr=1e-2), recovery=RecoveryConfig(iters=2))
label_pool(sys.argv[1], sys.argv[2], cfg, ray=label_ray.RayConfig(workers=2, flush_interval_s=0), batch_size=1,
           progress=False)
"""


def test_driver_killed_then_rerun_resumes(session, pool, tmp_path):
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    log = open(tmp_path / "driver.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(pool), str(out)], env=env, stdout=log, stderr=log)
    tree: list[int] = []
    nice: dict[int, int | None] = {}  # the nice value of every engine worker seen while the driver runs

    def sample() -> None:
        tree[:] = sorted(set(tree) | set(_descendants(proc.pid)))
        for p in tree:
            if _cmdline(p).startswith(("ray::fit_shard", "ray::IDLE")):
                nice[p] = _stat_field(p, 18)

    try:
        deadline = time.time() + 300  # Ray's start-up and two workers loading Anny, on a busy machine too
        while _summary_count(out) < 2 and proc.poll() is None and time.time() < deadline:
            sample()
            time.sleep(0.05)
        done_at_kill = _summary_count(out)
        assert proc.poll() is None and done_at_kill >= 2, (
            f"{done_at_kill} labels committed before the deadline; driver log: "
            f"{(tmp_path / 'driver.log').read_text()[-2000:]}")  # fmt: skip
        sample()
        assert nice and set(nice.values()) - {None} == {0}, nice  # the workers run at nice 0, not Ray's 15
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        _kill_all([proc.pid, *tree])  # the Ray processes the dead driver leaves behind
        log.close()
    assert 2 <= done_at_kill < N
    summary = label_pool(pool, out, _fast(), ray=RayConfig(workers=2), batch_size=1, progress=False)
    assert summary["run"]["skipped"] >= done_at_kill and summary["run"]["items"] <= N - done_at_kill
    _assert_same_labels(_single_process(pool, 1), out)  # an uninterrupted run, at the same batches


def test_without_ray_label_works_in_one_process(pool, single, tmp_path, monkeypatch):
    code = "import sys; sys.modules['ray'] = None; from everybody.fit.label_ray import ray_available; print(ray_available())"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.strip() == "False", res.stderr[-1000:]
    assert label_ray.ray_available()
    monkeypatch.setattr(label_ray, "ray_available", lambda: False)
    out = tmp_path / "lab"
    r = CliRunner().invoke(app, ["label", str(pool), "--out", str(out), "--workers", "2", "--batch", "3",
                                 "--schedule", "1P1Q", "--no-recover"])  # fmt: skip
    assert r.exit_code == 1, r.output  # 1: the corrupt item was dropped
    assert "Ray is not installed" in r.output and "everybody[distributed]" in r.output
    lab = _labels(out)
    assert lab["run"]["engine"] == "single process" and lab["labeled"] == N - 1 and lab["dropped"] == [CORRUPT]


def test_max_label_loss_drops_poor_labels(single, anny_coarse, tmp_path):
    from everybody import regressor as reg
    from everybody.regressor.train_data import load_train_data

    ds = single / "dataset"
    losses = sorted(r["label_loss"] for r in _labels(single)["items"] if r["status"] == "labeled")
    rcfg = reg.load_default().config
    full = load_train_data([str(ds)], rcfg, anny_coarse)
    assert len(full) == N - 1
    cut = load_train_data([str(ds)], rcfg, anny_coarse, max_label_loss=losses[1])
    assert len(cut) == 2 and bool(cut.has_gt.all())
    kept = {s for _, s in cut.sources}
    by_stem = {r["stem"]: r["label_loss"] for r in _labels(single)["items"]}
    assert all(by_stem[s] <= losses[1] for s in kept)
    half = keep_labels(ds, Dataset(ds).stems, "p50")
    assert int(half.sum()) == int(np.sum(np.array(losses) <= np.percentile(losses, 50)))
    assert keep_labels(tmp_path, [], "p50") is None  # no labels.json: nothing to filter
    plain = tmp_path / "plain"
    shutil.copytree(ds, plain)
    (plain / "labels.json").unlink()
    assert len(load_train_data([str(plain), str(ds)], rcfg, anny_coarse, max_label_loss=losses[1])) == N - 1 + 2
    with pytest.raises(ValueError, match="labels.json"):
        load_train_data([str(plain)], rcfg, anny_coarse, max_label_loss="p90")
    for bad in ("p0", "p101", "-1", "abc", "nan"):
        with pytest.raises(ValueError, match="--max-label-loss"):
            parse_label_rule(bad)
    r = CliRunner().invoke(app, ["train", "--data", str(ds), "--out", str(tmp_path / "c.pt"), "--max-label-loss", "x"])
    assert r.exit_code == 2 and "--max-label-loss" in r.output


def test_ray_config_and_device_are_checked(pool, tmp_path):
    with pytest.raises(ValueError, match="RayConfig.workers"):
        RayConfig(workers=0).validate()
    with pytest.raises(ValueError, match="RayConfig.threads_per_worker"):
        RayConfig(threads_per_worker=0).validate()
    with pytest.raises(ValueError, match="device 'cuda'"):
        fit_pool_ray(pool, tmp_path / "x", _fast(), RayConfig(workers=1), device="cuda")
    r = CliRunner().invoke(app, ["label", str(pool), "--out", str(tmp_path / "y"), "--workers", "0"])
    assert r.exit_code == 2 and "--workers" in r.output
