"""The paper's Figure 4 analogue (``everybody benchmark --plot``) from benchmark results."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from everybody.benchmark import plot_figure4
from everybody.cli import app
from everybody.fit.config import FitConfig


def _res(split: str, shift: float) -> dict:
    rows = {m: {"mpjpe": 40 + 10 * i + shift, "pve_t": 20 + 3 * i} for i, m in enumerate(("regressor", "omr+shape"))}
    rows["broken"] = {"mpjpe": None, "pve_t": None}  # a method without figures is left out
    return {"split": split, "n": 2, "seed": 1, "study": "methods", "methods": rows}


def test_figure4_png(tmp_path):
    out = plot_figure4([_res("obese", 0.0), _res("standard", 5.0)], tmp_path / "fig4.png")
    im = np.asarray(Image.open(out).convert("RGB"))
    assert im.shape[0] > 300 and im.shape[1] > 400
    assert (im.std(axis=(0, 1)) > 10).all()  # something was drawn


def test_plot_with_rejects_other_json(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"rows": []}')
    r = CliRunner().invoke(app, ["benchmark", "--n", "1", "--plot", str(tmp_path / "f.png"), "--plot-with", str(bad)])
    assert r.exit_code == 2 and "bad.json" in r.output and "methods" in r.output
    r = CliRunner().invoke(app, ["benchmark", "--study", "iterations", "--plot", str(tmp_path / "f.png")])
    assert r.exit_code == 2 and "Figure 4" in r.output
    for flag, value in (("--protocol", "bogus"), ("--preset", "bogus")):
        r = CliRunner().invoke(app, ["benchmark", "--n", "1", flag, value])
        assert r.exit_code == 2 and f"{flag} 'bogus'" in r.output


def test_iterations_protocols_tiny(tmp_path):
    """--study iterations is the paper's no-mask protocol (no L_shape, the shipped no-mask network, the
    nomask preset); --protocol masks is the variant with masks; a mask-seeing checkpoint has its masks
    hidden under no-masks. Tiny split, 1 iteration per step."""
    from dataclasses import replace

    from everybody import regressor as reg
    from everybody.benchmark import run_benchmark, table_rows

    def one_iter(preset):
        base = FitConfig.preset(preset)
        return replace(base, p_step=replace(base.p_step, iters=1), q_step=replace(base.q_step, iters=1))

    kw = dict(split="standard", n=2, seed=3, study="iterations", root=tmp_path, progress=False,
              methods=["regressor", "omr-1P1Q"], batch_size=2)  # fmt: skip
    blind = run_benchmark(**kw, base=one_iter("nomask"))
    seeing = run_benchmark(**kw, base=one_iter("anny"), protocol="masks")
    hidden = run_benchmark(**kw, base=one_iter("nomask"), checkpoint=reg.default_checkpoint_path())
    assert blind["protocol"] == "no-masks" and blind["base"] == {
        "checkpoint": "shipped nomask", "sees_masks": False, "trained_with_masks": False}
    assert seeing["protocol"] == "masks" and seeing["base"]["sees_masks"] and seeing["base"]["trained_with_masks"]
    assert not hidden["base"]["sees_masks"] and hidden["base"]["trained_with_masks"]
    # the same network's regressor row differs only through the hidden masks
    assert hidden["methods"]["regressor"]["pa_mpjpe"] != seeing["methods"]["regressor"]["pa_mpjpe"]
    # Table 1 under the no-mask protocol keeps the rows without L_shape, and EFT also at its own lr
    assert [r[0] for r in table_rows("methods", "no-masks")] == ["regressor", "smplify", "eft", "eft-lr1e-4", "omr"]
    assert all(not shape for _, _, shape, _ in table_rows("iterations", "no-masks"))
    with pytest.raises(ValueError, match="protocol"):
        run_benchmark(split="standard", n=2, protocol="bogus", root=tmp_path)
    with pytest.raises(ValueError, match="study"):
        run_benchmark(split="standard", n=2, study="bogus", root=tmp_path)


def test_paired_items_script():
    """benchmarks/paired_items.py pairs items by stem: A - B, its 95 % interval and the items A wins."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "paired_items.py"
    spec = importlib.util.spec_from_file_location("paired_items", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = [{"stem": f"s{i}", "mpjpe": 10.0 + i, "pa_mpjpe": 5.0} for i in range(4)]
    b = [{"stem": f"s{i}", "mpjpe": 12.0 + i + (i % 2), "pa_mpjpe": 5.0} for i in reversed(range(4))]
    b.append({"stem": "only-in-b", "mpjpe": 0.0, "pa_mpjpe": 0.0})
    res = mod.paired(a, b)
    assert res["mpjpe"]["n"] == 4 and res["mpjpe"]["mean_a_minus_b"] == -2.5 and res["mpjpe"]["a_better_items"] == 4
    lo, hi = res["mpjpe"]["ci95"]
    assert lo < -2.5 < hi < 0
    assert res["pa_mpjpe"]["mean_a_minus_b"] == 0 and res["pa_mpjpe"]["a_better_items"] == 0
    assert res["pve_t"] is None
