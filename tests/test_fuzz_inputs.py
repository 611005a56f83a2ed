"""Hostile and careless inputs (issue 15): every bad item isolated with a one-line reason, every
good item still fitted, resume that knows what it resumes, locked outputs, no unpickling, no
tracebacks at the CLI edge. Hand-made cases for each class plus hypothesis fuzzing of the readers."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image
from typer.testing import CliRunner

from everybody.cli import app
from everybody.data import DataError, FitWriter, read_fits
from everybody.evaluate import evaluate
from everybody.fit import FitConfig, fit_dataset
from everybody.synth import SynthConfig, generate

FAST = FitConfig(method="regressor")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "std"
    generate(root, split="standard", n=4, seed=21, config=SynthConfig(image_size=96, batch_size=4), progress=False)
    return root


@pytest.fixture(scope="module")
def fitted(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzzfit") / "out"
    summary = fit_dataset(tiny, out, FAST, batch_size=4, progress=False)
    assert [it["status"] for it in summary["items"]] == ["ok"] * 4, summary["items"]
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit(root: Path, fn) -> None:
    p = root / "annotations.json"
    obj = json.loads(p.read_text())
    fn(obj)
    p.write_text(json.dumps(obj))


def _status(summary) -> dict[str, str]:
    return {it["stem"]: it["status"] for it in summary["items"]}


# ----------------------------------------------------------------------------- per-item isolation


def test_bad_items_never_abort_a_fit(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stems = sorted(p.stem for p in (data / "masks").glob("*.png"))

    def mutate(obj):
        obj["annotations"][1]["bbox"] = [10.0, 10.0, 0.0, 0.0]  # zero-size box
        kp = obj["annotations"][2]["keypoints"]
        kp[0], kp[1], kp[2] = 1e30, 1e30, 2  # a keypoint at 1e30
    _edit(data, mutate)
    (data / "masks" / f"{stems[3]}.png").write_bytes(b"garbage")
    (data / "images" / f"{stems[0]}.png").write_bytes(b"\x89PNG\r\n\x1a\ntruncated")  # corrupt image, --viz
    summary = fit_dataset(data, tmp_path / "o", FAST, batch_size=4, progress=False, viz=True)
    st_ = _status(summary)
    assert st_[stems[0]] == "ok"
    assert st_[stems[1]] == st_[stems[2]] == st_[stems[3]] == "failed"
    err = {it["stem"]: it.get("error", "") for it in summary["items"]}
    assert "bbox" in err[stems[1]] and "keypoints" in err[stems[2]] and f"{stems[3]}.png" in err[stems[3]]
    assert all("\n" not in e for e in err.values())
    item0 = next(it for it in summary["items"] if it["stem"] == stems[0])
    assert "viz_error" in item0  # the picture failed, the fit and summary.json did not
    assert (tmp_path / "o" / "fits" / "summary.json").is_file()


def test_all_background_mask_is_implausible_and_eval_counts_it(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stem = sorted(p.stem for p in (data / "masks").glob("*.png"))[0]
    m = np.asarray(Image.open(data / "masks" / f"{stem}.png"))
    Image.fromarray(np.zeros_like(m)).save(data / "masks" / f"{stem}.png")
    summary = fit_dataset(data, tmp_path / "o", FAST, batch_size=4, progress=False)
    it = next(i for i in summary["items"] if i["stem"] == stem)
    assert it["status"] == "implausible" and "mask" in it["error"]
    assert sum(s == "ok" for s in _status(summary).values()) == 3
    fits = read_fits(tmp_path / "o")
    assert stem in fits.implausible and stem not in fits.ok_stems
    res = evaluate(tmp_path / "o", data, progress=False)
    assert res["n"] == 3 and [f["stem"] for f in res["failures"]] == [stem]


def test_plausibility_limits(tiny, tmp_path):
    from dataclasses import replace

    from everybody.fit.config import Plausibility

    cfg = replace(FAST, plausibility=Plausibility(height_m=(2.5, 2.7)))  # nobody is that tall
    summary = fit_dataset(tiny, tmp_path / "o", cfg, batch_size=4, progress=False)
    assert all(it["status"] == "implausible" and "body height" in it["error"] for it in summary["items"])


# ----------------------------------------------------------------------------- resume


def test_resume_refits_changed_and_failed_items_only(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stems = sorted(p.stem for p in (data / "masks").glob("*.png"))
    good_mask = (data / "masks" / f"{stems[1]}.png").read_bytes()
    (data / "masks" / f"{stems[1]}.png").write_bytes(b"bad")
    out = tmp_path / "o"
    assert _status(fit_dataset(data, out, FAST, batch_size=4, progress=False))[stems[1]] == "failed"

    def mtimes():
        return {p.name: p.stat().st_mtime_ns for p in (out / "fits").glob("*.npz")}

    before = mtimes()
    fit_dataset(data, out, FAST, batch_size=4, progress=False)  # nothing changed: nothing redone
    assert mtimes() == before
    (data / "masks" / f"{stems[1]}.png").write_bytes(good_mask)  # the mask fixed: retried
    _edit(data, lambda o: o["annotations"][2]["keypoints"].__setitem__(0, o["annotations"][2]["keypoints"][0] + 1))
    s = fit_dataset(data, out, FAST, batch_size=4, progress=False, retry_failed=False)
    assert _status(s)[stems[1]] == "ok"  # its fingerprint changed, so it is refitted anyway
    after = mtimes()
    changed = {n for n in after if after[n] != before.get(n)}
    assert changed == {f"{stems[1]}.npz", f"{stems[2]}.npz"}


def test_failed_items_retried_unless_told_not(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    out = tmp_path / "o"
    s = fit_dataset(data, out, FAST, batch_size=4, progress=False, limit=1)
    stem = s["items"][0]["stem"]
    summary_path = out / "fits" / "summary.json"
    obj = json.loads(summary_path.read_text())
    obj["items"][0].update(status="failed", error="old error")
    summary_path.write_text(json.dumps(obj))
    s = fit_dataset(data, out, FAST, batch_size=4, progress=False, limit=1, retry_failed=False)
    assert _status(s)[stem] == "failed"
    s = fit_dataset(data, out, FAST, batch_size=4, progress=False, limit=1)
    assert _status(s)[stem] == "ok"


def test_other_dataset_and_concurrent_writer_refused(tiny, fitted, tmp_path):
    other = _copy(tiny, tmp_path / "other")
    with pytest.raises(DataError, match="fits of the dataset .* not .*other"):
        fit_dataset(other, fitted, FAST, batch_size=4, progress=False)
    with FitWriter(tmp_path / "busy", "regressor"):
        with pytest.raises(DataError, match="another process"):
            fit_dataset(tiny, tmp_path / "busy", FAST, batch_size=4, progress=False)
    r = CliRunner().invoke(app, ["fit", str(other), "--out", str(fitted), "--method", "regressor"])
    assert r.exit_code == 2 and "dataset" in r.output and isinstance(r.exception, SystemExit)


# ----------------------------------------------------------------------------- eval


def test_eval_scores_or_fails_every_item(tiny, fitted, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stems = sorted(p.stem for p in (data / "gt").glob("*.npz"))
    z = dict(np.load(data / "gt" / f"{stems[0]}.npz"))
    z["joints3d"] = np.full((17, 3), 1e30, np.float32)
    np.savez(data / "gt" / f"{stems[0]}.npz", **z)  # absurd gt values
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(data / "masks" / f"{stems[1]}.png")  # wrong size
    res = evaluate(fitted, data, progress=False)
    why = {f["stem"]: f["reason"] for f in res["failures"]}
    assert set(why) == {stems[0], stems[1]} and res["n"] == 2 and res["n_gt"] == 4
    assert "joints3d" in why[stems[0]] and "10x10" in why[stems[1]]
    assert res["mean"]["mpjpe"] is not None and res["mean"]["mpjpe"] < 1e4
    # a duplicated entry: both entries fail, nothing is counted twice
    _edit(data, lambda o: o["images"].append({**o["images"][2], "id": 999}))
    res = evaluate(fitted, data, progress=False)
    assert res["n"] == 1 and res["n_gt"] == 5
    assert sum(f["stem"] == stems[2] for f in res["failures"]) == 2
    # a missing gt file is a failure of an item that has a mask (never "4 of 4")
    os.remove(data / "gt" / f"{stems[3]}.npz")
    res2 = evaluate(fitted, data, progress=False)
    assert res2["n"] + len(res2["failures"]) == res2["n_gt"]


def test_eval_follows_the_dataset_reader_for_subfolder_stems(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stem = sorted(p.stem for p in (data / "gt").glob("*.npz"))[0]
    for sub, ext in (("images", "png"), ("masks", "png"), ("gt", "npz")):
        (data / sub / "a").mkdir()
        (data / sub / f"{stem}.{ext}").rename(data / sub / "a" / f"{stem}.{ext}")
    _edit(data, lambda o: o["images"][0].update(file_name=f"a/{stem}.png"))
    out = tmp_path / "o"
    fit_dataset(data, out, FAST, batch_size=4, progress=False)
    assert (out / "fits" / "a" / f"{stem}.npz").is_file()
    res = evaluate(out, data, progress=False)
    assert res["n"] == 4 and not res["failures"] and f"a/{stem}" in [it["stem"] for it in res["items"]]


def test_eval_cli_exit_codes_and_outputs_never_overwrite_inputs(tiny, fitted, tmp_path):
    runner = CliRunner()
    ann = (tiny / "annotations.json").read_bytes()
    r = runner.invoke(app, ["eval", str(fitted), "--gt", str(tiny), "--per-item", str(tiny / "annotations.json")])
    assert r.exit_code == 2 and "inside the input" in r.output
    assert (tiny / "annotations.json").read_bytes() == ann
    r = runner.invoke(app, ["eval", str(fitted), "--gt", str(tiny), "--per-item", str(tmp_path)])
    assert r.exit_code == 2 and "directory" in r.output
    r = runner.invoke(app, ["eval", str(fitted), "--gt", str(tiny), "--per-item", str(tmp_path / "x.csv")])
    assert r.exit_code == 0 and (tmp_path / "x.csv").is_file()
    data = _copy(tiny, tmp_path / "d")
    for p in (data / "gt").glob("*.npz"):
        p.write_bytes(b"PK\x03\x04broken")
    for p in (data / "masks").glob("*.png"):
        p.unlink()
    r = runner.invoke(app, ["eval", str(fitted), "--gt", str(data)])
    assert r.exit_code == 1 and "0 of 4" in r.output  # nothing scored: not a success


# ----------------------------------------------------------------------------- CLI edge

BAD_OPTIONS = [
    (["synth", "{t}/s", "--batch", "0"], "--batch"),
    (["synth", "{t}/s", "--size", "7"], "--size"),
    (["synth", "{t}/s", "--size", "0"], "--size"),
    (["synth", "{t}/s", "--kp-drop", "2"], "--kp-drop"),
    (["synth", "{t}/s", "--mask-noise", "-4"], "--mask-noise"),
    (["synth", "{t}/s", "--split", "nope"], "--split"),
    (["fit", "{d}", "--out", "{t}/o", "--device", "banana"], "--device"),
    (["fit", "{d}", "--out", "{t}/o", "--device", "cuda:7"], "--device"),
    (["fit", "{d}", "--out", "{t}/o", "--limit", "0"], "--limit"),
    (["fit", "{d}", "--out", "{t}/o", "--limit", "-2"], "--limit"),
    (["fit", "{d}", "--out", "{t}/o", "--iters", "-5"], "--iters"),
    (["fit", "{d}", "--out", "{t}/o", "--batch", "0"], "--batch"),
    (["fit", "{d}", "--out", "{t}/o", "--q-lr", "nan"], "--q-lr"),
    (["fit", "{d}", "--out", "{t}/o", "--schedule", "0P1Q"], "--schedule"),
    (["fit", "{d}", "--out", "{t}/o", "--schedule", "99999P99999Q"], "--schedule"),
    (["label", "{d}", "--out", "{t}/o", "--schedule", "0P1Q"], "--schedule"),
    (["eval", "{t}", "--gt", "{d}", "--device", "banana"], "--device"),
    (["train", "--data", "{d}", "--out", "{t}/m.pt", "--epochs", "0"], "--epochs"),
    (["benchmark", "--n", "0"], "--n"),
]


@pytest.mark.parametrize(("argv", "option"), BAD_OPTIONS)
def test_bad_options_give_one_line_errors(tiny, tmp_path, argv, option):
    r = CliRunner().invoke(app, [a.format(t=tmp_path, d=tiny) for a in argv])
    assert r.exit_code == 2, r.output
    assert isinstance(r.exception, SystemExit), r.exception
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and option in lines[0], r.output


def test_fit_exit_codes(tiny, tmp_path):
    data = _copy(tiny, tmp_path / "d")
    stem = sorted(p.stem for p in (data / "masks").glob("*.png"))[0]
    (data / "masks" / f"{stem}.png").write_bytes(b"bad")
    r = CliRunner().invoke(app, ["fit", str(data), "--out", str(tmp_path / "o"), "--method", "regressor"])
    assert r.exit_code == 1 and "3 fitted, 0 implausible, 1 failed" in r.output and stem in r.output
    deep = _copy(tiny, tmp_path / "deep")
    (deep / "annotations.json").write_text("[" * 100_000 + "]" * 100_000)
    r = CliRunner().invoke(app, ["fit", str(deep), "--out", str(tmp_path / "o2"), "--method", "regressor"])
    assert r.exit_code == 2 and "annotations.json" in r.output


# ----------------------------------------------------------------------------- no code execution


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_smpl_and_prior_files_are_never_unpickled_unsafely(tmp_path):
    from everybody.body.smpl_file import read_smpl_file
    from everybody.priors_smpl import GMMPosePrior

    marker = tmp_path / "pwned"
    pkl = tmp_path / "SMPL_NEUTRAL.pkl"
    pkl.write_bytes(pickle.dumps({"v_template": _Evil(marker)}, protocol=2))
    with pytest.raises(Exception, match="SMPL_NEUTRAL.pkl"):
        read_smpl_file(pkl)
    npz = tmp_path / "smpl.npz"
    np.savez(npz, v_template=np.array([_Evil(marker)], dtype=object))
    with pytest.raises(Exception, match="smpl.npz"):
        read_smpl_file(npz)
    gmm = tmp_path / "gmm.pkl"
    gmm.write_bytes(pickle.dumps({"means": _Evil(marker)}))
    with pytest.raises(Exception, match="gmm.pkl"):
        GMMPosePrior.load(gmm)
    assert not marker.exists()


# ----------------------------------------------------------------------------- caches


def test_corrupt_cache_files_are_named_and_rebuilt(tmp_path):
    from everybody.body.anny import CacheWarning, _check_float, load_cache_array

    def check(a):
        return _check_float(a, 1, None, 5, 0.1)

    good = tmp_path / "good.npy"
    np.save(good, np.zeros(5, np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_cache_array(good, check).shape == (5,)
    for name, write in [
        ("nan.npy", lambda p: np.save(p, np.full(5, np.nan, np.float32))),
        ("short.npy", lambda p: np.save(p, np.zeros(4, np.float32))),
        ("trunc.npy", lambda p: p.write_bytes(good.read_bytes()[:60])),
        ("pickled.npy", lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)),
    ]:
        p = tmp_path / name
        write(p)
        with pytest.warns(CacheWarning, match=name):
            assert load_cache_array(p, check) is None
        assert not p.exists()


# ----------------------------------------------------------------------------- hypothesis

_values = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.lists(st.integers(), max_size=3),
)  # fmt: skip


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(["id", "file_name", "width", "height", "camera"]), _values), max_size=4),
       st.integers(min_value=0, max_value=2))  # fmt: skip
def test_eval_reader_isolates_any_bad_entry(tmp_path_factory, edits, target):
    """Any mutation of an images entry makes that entry (and its duplicates) a failure, never a crash."""
    from everybody.evaluate import eval_view

    root = tmp_path_factory.mktemp("h")
    images = [{"id": i, "file_name": f"s{i}.png", "width": 8, "height": 8} for i in range(3)]
    for key, val in edits:
        images[target][key] = val
    (root / "annotations.json").write_text(json.dumps({"images": images}))
    ds, failures = eval_view(root)
    assert len(ds.stems) + len(failures) == 3
    assert len(set(ds.stems)) == len(ds.stems)
    for f in failures:
        assert "\n" not in f["reason"] and "annotations.json" in f["reason"]


@settings(max_examples=40, deadline=None)
@given(st.dictionaries(st.sampled_from(["method", "settings", "items", "dataset"]), _values, max_size=4))
def test_fit_summary_reader_only_raises_data_errors(tmp_path_factory, obj):
    root = tmp_path_factory.mktemp("s")
    (root / "fits").mkdir()
    (root / "fits" / "summary.json").write_text(json.dumps(obj))
    try:
        read_fits(root)
    except DataError as e:
        assert "\n" not in str(e)
