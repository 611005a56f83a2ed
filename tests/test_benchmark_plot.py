"""The paper's Figure 4 analogue (``everybody benchmark --plot``) from benchmark results."""

from __future__ import annotations

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from everybody.benchmark import plot_figure4
from everybody.cli import app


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
