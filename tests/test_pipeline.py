"""End to end on a tiny synthetic split: synth -> fit (every method) -> eval, resume, failures, CLI."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from typer.testing import CliRunner

from everybody.cli import app
from everybody.evaluate import evaluate
from everybody.fit import FitConfig, PStepConfig, QStepConfig, fit_dataset
from everybody.fit.recover import RecoveryConfig
from everybody.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "obese"
    generate(root, split="obese", n=4, seed=7, config=SynthConfig(image_size=128, batch_size=4), progress=False)
    return root


def _fast(method: str, shape: bool = True, schedule: str = "1P1Q") -> FitConfig:
    return FitConfig(method=method, shape_loss=shape, schedule=schedule,
                     p_step=PStepConfig(iters=2, lr=1e-4, trainable="head"), q_step=QStepConfig(iters=2, lr=1e-2),
                     recovery=RecoveryConfig(iters=2))  # fmt: skip


@pytest.mark.parametrize("method", ["regressor", "smplify", "eft", "omr"])
def test_fit_every_method_and_eval(tiny, tmp_path, method):
    out = tmp_path / method
    summary = fit_dataset(tiny, out, _fast(method), batch_size=4, progress=False, viz=(method == "omr"))
    assert [it["status"] for it in summary["items"]] == ["ok"] * 4
    res = evaluate(out, tiny, progress=False)
    assert res["n"] == 4 and not res["failures"]
    for key in ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc", "miou", "part_f1"):
        assert res["mean"][key] is not None
    assert 0 < res["mean"]["pa_mpjpe"] < 400 and 0 <= res["mean"]["miou"] <= 1
    if method == "omr":
        assert len(list((out / "viz").glob("*.png"))) == 4


def test_shape_loss_improves_masks(tiny, tmp_path):
    """A Q-step with L_shape fits the part masks better than the regressor alone."""
    cfg = FitConfig(method="smplify", q_step=QStepConfig(iters=30, lr=1e-2))
    fit_dataset(tiny, tmp_path / "reg", FitConfig(method="regressor"), batch_size=4, progress=False)
    fit_dataset(tiny, tmp_path / "q", cfg, batch_size=4, progress=False)
    base = evaluate(tmp_path / "reg", tiny, progress=False)["mean"]["miou"]
    fitted = evaluate(tmp_path / "q", tiny, progress=False)["mean"]["miou"]
    assert fitted > base


def test_resume_and_item_failure(tiny, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny, data)
    bad = sorted((data / "masks").glob("*.png"))[1]
    bad.write_bytes(b"not a png")
    out = tmp_path / "fits"
    summary = fit_dataset(data, out, _fast("regressor"), batch_size=4, progress=False)
    status = {it["stem"]: it["status"] for it in summary["items"]}
    assert status[bad.stem] == "failed" and sum(s == "ok" for s in status.values()) == 3
    failed = next(it for it in summary["items"] if it["status"] == "failed")
    assert "png" in failed["error"].lower() or bad.name in failed["error"]
    before = {p.name: p.stat().st_mtime_ns for p in (out / "fits").glob("*.npz")}
    fit_dataset(data, out, _fast("regressor"), batch_size=4, progress=False)  # resume: nothing redone
    after = {p.name: p.stat().st_mtime_ns for p in (out / "fits").glob("*.npz")}
    assert before == after
    res = evaluate(out, data, progress=False)
    assert [f["stem"] for f in res["failures"]] == [bad.stem]


def test_cli_fit_eval_json(tiny, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(app, ["fit", str(tiny), "--out", str(out), "--method", "regressor", "--batch", "4"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["eval", str(out), "--gt", str(tiny), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.index("{"):])
    assert res["n"] == 4 and set(res["mean"]) >= {"mpjpe", "pve_t", "miou", "fb_f1"}
    r = runner.invoke(app, ["fit", str(tiny), "--out", str(out), "--method", "nope"])
    assert r.exit_code == 2 and "method" in r.output
    r = runner.invoke(app, ["fit", str(tmp_path / "missing"), "--out", str(out)])
    assert r.exit_code == 2 and "missing" in r.output


def test_regressor_output_is_finite(tiny):
    from everybody import regressor as reg
    from everybody.data import Dataset, load_batch
    from everybody.fit import build_targets

    net = reg.load_default()
    t = build_targets(load_batch(Dataset(tiny), [0, 1]), net, 64, "cpu")
    pred = net(t.proxy)
    assert all(torch.isfinite(v).all() for v in (pred.pose, pred.shape, pred.cam, pred.rotmat, pred.pose6d))


def test_label_pool_makes_a_training_set(tmp_path):
    from everybody.data import Dataset, read_gt
    from everybody.fit.labels import label_pool

    pool = tmp_path / "pool"
    generate(pool, split="pool", n=3, seed=9, config=SynthConfig(image_size=128, batch_size=4), progress=False)
    assert not (pool / "gt").exists()
    summary = label_pool(pool, tmp_path / "lab", _fast("omr"), batch_size=4, progress=False)
    ds = Dataset(tmp_path / "lab" / "dataset")
    assert summary["labeled"] == 3 == len(ds) and bool(ds.has_gt.all()) and bool(ds.has_mask.all())
    gt = read_gt(tmp_path / "lab" / "dataset" / "gt" / f"{ds.stems[0]}.npz")
    assert gt["body_model"].startswith("anny") and len(gt["params"]["pose"]) == 22


def test_label_with_each_labeller(tmp_path):
    """``label_pool`` labels with SMPLify and EFT too (the paper's Table 3); the method is recorded,
    and the CLI refuses a method that makes no labels, naming the flag."""
    from everybody.fit.labels import label_pool

    pool = tmp_path / "pool"
    generate(pool, split="pool", n=2, seed=9, config=SynthConfig(image_size=128, batch_size=4), progress=False)
    for method in ("smplify", "eft"):
        summary = label_pool(pool, tmp_path / method, _fast(method), batch_size=4, progress=False)
        assert summary["method"] == method and summary["labeled"] == 2
    with pytest.raises(ValueError, match="labellers"):
        label_pool(pool, tmp_path / "reg", _fast("regressor"), batch_size=4, progress=False)
    r = CliRunner().invoke(app, ["label", str(pool), "--out", str(tmp_path / "x"), "--method", "regressor"])
    assert r.exit_code == 2 and "--method" in r.output
